"""The evidence benchmark's results as published: success over seeds per setting, the paired
differences against DP-DiT with their bootstrap intervals (``benchmarks.bootstrap``), the markdown
tables and the plot (``results.md`` and ``results.png`` beside each ``results.json`` under
``benchmarks/results/``).

Used by ``benchmarks/evidence.py``, which rewrites both after every evaluation.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from pathlib import Path

from benchmarks.bootstrap import paired_difference
from benchmarks.runner import LABELS


def _task(row: dict) -> str:
    placement = row.get("placement", "default")
    return row["task"] if placement == "default" else f"{row['task']} ({placement})"


def summarise(results: list[dict]) -> dict[tuple, dict]:
    """Mean and std of success (%) over seeds for each (task, demos, method, priority, shift)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in results:
        groups[(_task(row), row["demos"], row["method"], row["priority"], row["shift"])].append(row)
    summary = {}
    for key, rows in groups.items():
        rates = [row["success"] for row in sorted(rows, key=lambda row: row["seed"])]
        summary[key] = {
            "rates": rates,
            "mean": statistics.fmean(rates),
            "std": statistics.pstdev(rates) if len(rates) > 1 else 0.0,
            "seeds": len(rows),
            "train_min": statistics.fmean(row["train_s"] for row in rows) / 60,
            "eval_min": statistics.fmean(row["eval_s"] for row in rows) / 60,
        }
    return summary


def markdown_table(summary: dict[tuple, dict]) -> str:
    lines = [
        "| task | demos | method | priority | shift | success % (mean ± std) | per seed | seeds "
        "| train min/run | eval min/run |",
        "|---|---:|---|---|---|---:|---|---:|---:|---:|",
    ]
    for (task, demos, method, priority, shift), value in sorted(summary.items()):
        lines.append(
            f"| {task} | {demos} | {LABELS.get(method, method)} | {priority or '-'} | {shift} "
            f"| {value['mean']:.1f} ± {value['std']:.1f} | {' / '.join(f'{rate:.0f}' for rate in value['rates'])} "
            f"| {value['seeds']} | {value['train_min']:.1f} | {value['eval_min']:.1f} |"
        )
    return "\n".join(lines)


def baseline_of(method: str) -> str:
    """What a method is compared with: DP-DiT, or DP-DiT fine-tuned on the same shifted demos."""
    return "dp_dit_adapted" if method.endswith("_adapted") else "dp_dit"


def paired(results: list[dict]) -> dict[tuple, dict]:
    """Per (task, demos, method, priority, shift): the paired per-seed difference of success against
    its baseline (``baseline_of``) on the same setting, with the bootstrap 95% interval."""
    cells: dict[tuple, dict[int, tuple[float, int]]] = defaultdict(dict)
    for row in results:
        key = (_task(row), row["demos"], row["method"], row["priority"], row["shift"])
        cells[key][row["seed"]] = (row["success"], row["episodes"])
    comparisons = {}
    for (task, demos, method, priority, shift), by_seed in sorted(cells.items()):
        if method in ("dp_dit", "dp_dit_adapted"):
            continue
        baseline = cells.get((task, demos, baseline_of(method), "", shift))
        if baseline and set(baseline) & set(by_seed):
            comparisons[(task, demos, method, priority, shift)] = paired_difference(by_seed, baseline)
    return comparisons


def paired_table(comparisons: dict[tuple, dict]) -> str:
    lines = [
        "| task | demos | method | priority | shift | vs | per-seed difference (points) | mean | 95% CI |",
        "|---|---:|---|---|---|---|---|---:|---|",
    ]
    for (task, demos, method, priority, shift), result in comparisons.items():
        low, high = result["ci"]
        lines.append(
            f"| {task} | {demos} | {LABELS.get(method, method)} | {priority or '-'} | {shift} "
            f"| {LABELS[baseline_of(method)]} | {' / '.join(f'{d:+.0f}' for d in result['per_seed'])} "
            f"| {result['mean']:+.1f} | {low:+.1f} to {high:+.1f} |"
        )
    return "\n".join(lines)


def learning_curves(results: list[dict]) -> dict[str, list[tuple[int, float]]]:
    """Validation success per checkpoint step, mean over seeds, per (task, demos, method, priority);
    from the rows whose checkpoint was selected (``curve``), default scene."""
    points: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in results:
        if row.get("curve") and row["shift"] == "none":
            label = f"{_task(row)} {row['demos']}d {LABELS.get(row['method'], row['method'])} {row['priority']}".strip()
            for point in row["curve"]:
                points[label][point["step"]].append(point["success"])
    return {label: sorted((step, statistics.fmean(v)) for step, v in steps.items()) for label, steps in points.items()}


def plot(summary: dict[tuple, dict], path: Path, curves: dict[str, list[tuple[int, float]]] | None = None) -> None:
    """Success vs demos (default scene), success per shift (one bar per setting) and, when checkpoints
    were selected, the validation learning curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if curves:
        fig, (ax_demos, ax_shift, ax_curves) = plt.subplots(1, 3, figsize=(19, 4.5))
        for label, points in curves.items():
            steps, success = zip(*points, strict=True)
            ax_curves.plot(steps, success, marker="o", label=label)
        ax_curves.set(xlabel="training step", ylabel="validation success %", title="Validation learning curves",
                      ylim=(-5, 105))
        ax_curves.legend(fontsize=6)
    else:
        fig, (ax_demos, ax_shift) = plt.subplots(1, 2, figsize=(13, 4.5))
    by_method: dict[str, list] = defaultdict(list)
    for (task, demos, method, priority, shift), value in sorted(summary.items()):
        label = f"{task} {LABELS.get(method, method)} {priority}".strip()
        if shift == "none":
            by_method[label].append((demos, value["mean"], value["std"]))
    for label, points in by_method.items():
        demos, means, stds = zip(*sorted(points), strict=True)
        ax_demos.errorbar(demos, means, yerr=stds, marker="o", capsize=3, label=label)
    ax_demos.set(xlabel="demonstrations", ylabel="success %", title="Success vs demonstrations", ylim=(-5, 105))
    ax_demos.legend(fontsize=6)
    shifted = [(k, v) for k, v in sorted(summary.items())]
    labels = [f"{LABELS.get(k[2], k[2])} {k[3]}\n{k[0]} {k[1]}d {k[4]}" for k, _ in shifted]
    ax_shift.barh(range(len(shifted)), [v["mean"] for _, v in shifted], xerr=[v["std"] for _, v in shifted])
    ax_shift.set_yticks(range(len(shifted)), labels, fontsize=5)
    ax_shift.set(xlabel="success %", title="Success per setting and shift", xlim=(0, 105))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
