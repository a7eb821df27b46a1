"""The evidence benchmark's results as published: success over seeds per setting, its markdown
table and its plot (``results.md`` and ``results.png`` beside each ``results.json`` under
``benchmarks/results/``).

Used by ``benchmarks/evidence.py``, which rewrites both after every evaluation.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from pathlib import Path

from benchmarks.runner import LABELS


def summarise(results: list[dict]) -> dict[tuple, dict]:
    """Mean and std of success (%) over seeds for each (task, demos, method, priority, shift)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in results:
        groups[(row["task"], row["demos"], row["method"], row["priority"], row["shift"])].append(row)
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


def plot(summary: dict[tuple, dict], path: Path) -> None:
    """Success vs demos (default scene) and success per shift, one bar group per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
