"""The evidence benchmark's results as published: success over seeds per setting, the paired
differences against DP-DiT with their bootstrap intervals (``benchmarks.harness.bootstrap``), the markdown
tables and the plot (``results.md`` and ``results.png`` beside each ``results.json`` under
``benchmarks/results/``).

Used by ``benchmarks/experiments/evidence.py``, which rewrites both after every evaluation; to rewrite them from
the rows on disk alone (after a change to the report, or with runners stopped)::

    python -m benchmarks.harness.report benchmarks/results/push-v3-vision-narrow benchmarks/results/push-v3-vision-wide
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

from benchmarks.harness.bootstrap import format_interval, format_per_seed, format_points, paired_difference
from benchmarks.harness.locks import root_lock
from benchmarks.harness.methods import LABELS


def _task(row: dict) -> str:
    """The task as the tables name it: with its placement range and the cue of its demos (E5), if any."""
    placement, cue = row.get("placement", "default"), row.get("cue", "none")
    details = [placement] * (placement != "default") + [f"cue {cue}"] * (cue != "none")
    return f"{row['task']} ({', '.join(details)})" if details else row["task"]


def _condition(row: dict) -> str:
    """The test condition: the scene shift and, where the cue differs from none, the cue shown (E5)."""
    cue = row.get("cue_condition", "none")
    return row["shift"] if cue == "none" else f"{row['shift']}, cue {cue}"


def summarise(results: list[dict]) -> dict[tuple, dict]:
    """Mean and std of success (%) over seeds for each (task, demos, method, priority, shift)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in results:
        groups[(_task(row), row["demos"], row["method"], row["priority"], _condition(row))].append(row)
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
        key = (_task(row), row["demos"], row["method"], row["priority"], _condition(row))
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
        lines.append(
            f"| {task} | {demos} | {LABELS.get(method, method)} | {priority or '-'} | {shift} "
            f"| {LABELS[baseline_of(method)]} | {format_per_seed(result['per_seed'])} "
            f"| {format_points(result['mean'])} | {format_interval(result['ci'])} |"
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


ROW_KEYS = {"task", "demos", "seed", "method", "priority", "shift", "success", "episodes", "train_s", "eval_s"}


def panels(summary: dict[tuple, dict], curves: dict | None = None) -> list[str]:
    """The plot's panels, left to right: success against the number of demonstrations (only where a
    task has more than one), success per scene for each (task, demos), and the learning curves."""
    demo_counts: dict[str, set[int]] = defaultdict(set)
    for task, demos, *_ in summary:
        demo_counts[task].add(demos)
    names = ["Success vs demonstrations"] if any(len(counts) > 1 for counts in demo_counts.values()) else []
    names += [f"{task}, {demos} demos" for task, demos in sorted({key[:2] for key in summary})]
    return names + (["Validation learning curves"] if curves else [])


def _policy_label(method: str, priority: str) -> str:
    return f"{LABELS.get(method, method)} {priority}".strip()


def plot(summary: dict[tuple, dict], path: Path, curves: dict[str, list[tuple[int, float]]] | None = None) -> None:
    """The panels of ``panels``: a bar per policy and scene (mean over seeds, std as the error bar,
    each seed a dot), success against demonstrations, and the validation learning curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = panels(summary, curves)
    fig, axes = plt.subplots(1, len(names), figsize=(6.5 * len(names), 4.8), squeeze=False)
    axes = dict(zip(names, axes[0], strict=True))
    if "Success vs demonstrations" in axes:
        by_policy: dict[str, list] = defaultdict(list)
        for (task, demos, method, priority, shift), value in sorted(summary.items()):
            if shift == "none":
                by_policy[f"{task} {_policy_label(method, priority)}"].append((demos, value["mean"], value["std"]))
        ax = axes["Success vs demonstrations"]
        for label, points in by_policy.items():
            demos, means, stds = zip(*sorted(points), strict=True)
            ax.errorbar(demos, means, yerr=stds, marker="o", capsize=3, label=label)
        ax.set(xlabel="demonstrations", ylabel="success %", title="Success vs demonstrations", ylim=(-5, 105))
        ax.legend(fontsize=6)
    for task, demos in sorted({key[:2] for key in summary}):
        cells = {key[2:]: value for key, value in summary.items() if key[:2] == (task, demos)}
        policies = sorted({(method, priority) for method, priority, _ in cells})
        shifts = sorted({shift for *_, shift in cells}, key=lambda s: (s != "none", s))  # the default scene first
        width = 0.8 / len(policies)
        ax = axes[f"{task}, {demos} demos"]
        for index, policy in enumerate(policies):
            offset = (index - (len(policies) - 1) / 2) * width
            present = [(x, cells[(*policy, shift)]) for x, shift in enumerate(shifts) if (*policy, shift) in cells]
            xs = [x + offset for x, _ in present]
            bars = ax.bar(xs, [v["mean"] for _, v in present], width * 0.92, yerr=[v["std"] for _, v in present],
                          capsize=2, label=_policy_label(*policy))
            for x, (_, value) in zip(xs, present, strict=True):
                ax.scatter([x] * len(value["rates"]), value["rates"], s=6, color="black", zorder=3)
            ax.bar_label(bars, fmt="%.0f", fontsize=5, padding=2)
        ax.set_xticks(range(len(shifts)), shifts)
        ax.set(ylabel="success %", ylim=(0, 105))
        ax.set_title(f"{task}, {demos} demos (bars: mean ± std over seeds; dots: seeds)", fontsize=9)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, frameon=False)
    if curves:
        ax = axes["Validation learning curves"]
        for label, points in curves.items():
            steps, success = zip(*points, strict=True)
            ax.plot(steps, success, marker="o", label=label)
        ax.set(xlabel="training step", ylabel="validation success %", title="Validation learning curves",
               ylim=(-5, 105))
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


def write_report(root: Path, results: list[dict]) -> None:
    """``results.md`` (success per cell, then paired differences against DP-DiT) and ``results.png``."""
    summary = summarise(results)
    text = markdown_table(summary) + "\n"
    comparisons = paired(results)
    if comparisons:
        text += ("\nPaired per-seed differences against DP-DiT (same seeds, same evaluation episodes), with "
                 "a bootstrap 95% interval over seeds and episodes (`benchmarks/harness/bootstrap.py`):\n\n")
        text += paired_table(comparisons) + "\n"
    (root / "results.md").write_text(text)
    plot(summary, root / "results.png", learning_curves(results))


def main() -> None:
    parser = argparse.ArgumentParser(description="Rewrite results.md and results.png from each root's results.json.")
    parser.add_argument("roots", type=Path, nargs="+", help="evidence roots (folders holding a results.json)")
    args = parser.parse_args()
    for root in args.roots:  # every root checked before any is written
        path = root / "results.json"
        if not path.is_file():
            parser.error(f"roots: {path} does not exist (expected an evidence root)")
        rows = json.loads(path.read_text())
        if not isinstance(rows, list) or not all(isinstance(row, dict) and ROW_KEYS <= row.keys() for row in rows):
            parser.error(f"roots: {path} is not a list of evidence rows (each with {', '.join(sorted(ROW_KEYS))})")
    for root in args.roots:
        with root_lock(root):  # the lock the runners write their rows under
            write_report(root, json.loads((root / "results.json").read_text()))
        print(f"{root}: results.md, results.png")


if __name__ == "__main__":
    main()
