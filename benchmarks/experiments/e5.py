"""E5 (issue 61, pre-registered in BENCHMARKS.md): does FDP resist a visual shortcut that DP-DiT takes?

Reads the rows ``benchmarks.experiments.evidence`` wrote into an E5 root's ``results.json`` (the demos'
cue ``as_trained``, and the control's ``random``; each row one policy, training seed and cue condition,
with its per-episode outcomes on the same test episodes) and prints the registered statistics, each
paired per training seed and episode (``paired_seeds_and_episodes``: every cue condition and policy of a
seed sees the same episodes and, since each chunk's noise is keyed by the episode, the same noise):

1. the primary one: FDP block-wise minus DP-DiT under the flipped cue (and minus DP-DiT at FDP's total
   updates), with the project's verdict words (``verdict``: holds when the interval excludes 0 above);
2. each policy's drop from the cue as trained to flipped (and to neutral);
3. beside them: FDP's drop minus DP-DiT's (per episode, the change under FDP minus the change under
   DP-DiT).

Reads only; nothing is evaluated here. ``--json`` writes the numbers.

    .venv/bin/python -m benchmarks.experiments.e5 runs/e5 --json benchmarks/results/e5/e5.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.harness.bootstrap import format_interval, format_per_seed, format_points, paired_seeds_and_episodes, verdict
from benchmarks.harness.methods import LABELS

POLICIES = ("dp_dit", "dp_dit_equal", "fdp_blockwise", "fdp_base")  # trained on the as_trained demos
CONTROL = ("random", "dp_dit")  # (training cue, policy): DP-DiT on demos whose cue predicts nothing
CONDITIONS = ("as_trained", "flipped", "neutral")


def outcomes(rows: list[dict]) -> dict[tuple[str, str, str], dict[int, list[float]]]:
    """(training cue, method, cue condition) -> training seed -> per-episode successes (1.0 / 0.0)."""
    table: dict[tuple[str, str, str], dict[int, list[float]]] = {}
    for row in rows:
        if row.get("shift", "none") != "none" or "successes" not in row:
            continue
        key = (row.get("cue", "none"), row["method"], row.get("cue_condition", "none"))
        per_seed = table.setdefault(key, {})
        if row["seed"] in per_seed:
            raise ValueError(f"two rows for {key}, seed {row['seed']}: one E5 root holds one task and budget")
        per_seed[row["seed"]] = [float(s) for s in row["successes"]]
    return table


def drop(table: dict, cue: str, method: str, condition: str) -> dict | None:
    """``method``'s success under ``condition`` minus under the cue as trained, paired."""
    shown, trained = table.get((cue, method, condition)), table.get((cue, method, "as_trained"))
    return paired_seeds_and_episodes(shown, trained) if shown and trained else None


def analyse(rows: list[dict]) -> dict:
    table = outcomes(rows)
    result: dict = {"success": {}, "primary": {}, "drops": {}, "drop_differences": {}}
    for (cue, method, condition), per_seed in sorted(table.items()):
        rates = {seed: 100 * sum(v) / len(v) for seed, v in sorted(per_seed.items())}
        result["success"][f"{cue}/{method}/{condition}"] = {
            "per_seed": rates, "mean": sum(rates.values()) / len(rates), "episodes": sum(map(len, per_seed.values()))}
    flipped = table.get(("as_trained", "fdp_blockwise", "flipped"))
    for baseline in ("dp_dit", "dp_dit_equal"):
        other = table.get(("as_trained", baseline, "flipped"))
        if flipped and other:
            stats = paired_seeds_and_episodes(flipped, other)
            result["primary"][f"fdp_blockwise - {baseline}, flipped"] = {**stats, "verdict": verdict(stats)}
    for cue, method in [*(("as_trained", m) for m in POLICIES), CONTROL]:
        for condition in ("flipped", "neutral"):
            stats = drop(table, cue, method, condition)
            if stats:
                result["drops"][f"{cue}/{method}: {condition} - as_trained"] = stats
    for baseline in ("dp_dit", "dp_dit_equal"):
        fdp, other = table.get(("as_trained", "fdp_blockwise", "flipped")), table.get(("as_trained", baseline, "flipped"))
        fdp_trained = table.get(("as_trained", "fdp_blockwise", "as_trained"))
        other_trained = table.get(("as_trained", baseline, "as_trained"))
        if fdp and other and fdp_trained and other_trained:
            seeds = sorted(set(fdp) & set(other) & set(fdp_trained) & set(other_trained))
            changes = {s: [a - b for a, b in zip(fdp[s], fdp_trained[s], strict=True)] for s in seeds}
            baseline_changes = {s: [a - b for a, b in zip(other[s], other_trained[s], strict=True)] for s in seeds}
            stats = paired_seeds_and_episodes(changes, baseline_changes)
            result["drop_differences"][f"fdp_blockwise's drop - {baseline}'s"] = {**stats, "verdict": verdict(stats)}
    return result


def label(cue: str, method: str) -> str:
    """A policy as the tables name it; the control is the one trained on random-cue demos."""
    return LABELS.get(method, method) + (" (control: random cue in its demos)" if cue == "random" else "")


def markdown(result: dict) -> str:
    lines = ["| policy | cue condition | success % (mean) | per seed | episodes |", "|---|---|---:|---|---:|"]
    for key, cell in result["success"].items():
        cue, method, condition = key.split("/")
        per_seed = " / ".join(f"{v:.0f}" for v in cell["per_seed"].values())
        lines.append(f"| {label(cue, method)} | {condition} | {cell['mean']:.1f} | {per_seed} | {cell['episodes']} |")
    lines += ["", "| statistic | mean (points) | 95% interval | per seed | discordant episodes | verdict |",
              "|---|---:|---|---|---|---|"]
    for group in ("primary", "drops", "drop_differences"):
        for key, stats in result[group].items():
            if group == "drops":  # "<cue>/<method>: <condition> - as_trained"
                policy, change = key.split(": ")
                name = f"{label(*policy.split('/'))}: {change}"
            else:
                name = key
            lines.append(f"| {name} | {format_points(stats['mean'])} | {format_interval(stats['ci'])} | "
                         f"{format_per_seed(stats['per_seed'])} | {' / '.join(map(str, stats['discordant']))} | "
                         f"{stats.get('verdict', '')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="the E5 root (its results.json)")
    parser.add_argument("--json", type=Path, help="write the numbers here too")
    args = parser.parse_args(argv)
    results = args.root / "results.json"
    if not results.is_file():
        parser.error(f"{results} does not exist (expected the E5 root of benchmarks.experiments.evidence)")
    result = analyse(json.loads(results.read_text()))
    print(markdown(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
