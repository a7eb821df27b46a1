"""Per-episode statistics of ``lerobot-eval`` runs beyond the success rate.

Where every policy is at 0% success, the return and how far episodes got still tell the
policies apart. Adroit Door's dense reward adds 2 once the door is opened past 0.2 rad (unlatched)
and 8 more past 1.0 rad (success is 1.35 rad), and its other terms stay within +-0.3, so
``--above 1.5 9.5`` counts the episodes that unlatched the door and those that swung it past 1.0 rad
at least once:

    .venv/bin/python -m benchmarks.experiments.episode_stats benchmarks/results/door-lowdim --above 1.5 9.5

Arguments are ``eval_info.json`` files or folders searched for them. ``--over-seeds`` merges the runs
whose paths differ only in their ``seed<N>`` folder into one row of mean ± std over seeds:

    .venv/bin/python -m benchmarks.experiments.episode_stats benchmarks/results/door-lowdim-3000 --above 1.5 9.5 --over-seeds
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
from pathlib import Path


def eval_files(paths: list[Path]) -> list[Path]:
    found = []
    for path in paths:
        found += sorted(path.rglob("eval_info.json")) if path.is_dir() else [path]
    if not found:
        raise SystemExit(f"no eval_info.json under {', '.join(map(str, paths))}")
    return found


def episode_stats(eval_info: dict, above: list[float]) -> dict:
    """Success %, mean return and the % of episodes whose max step reward reached each threshold."""
    max_rewards, sum_rewards, successes = [], [], []
    for task in eval_info["per_task"]:
        metrics = task["metrics"]
        max_rewards += metrics["max_rewards"]
        sum_rewards += metrics["sum_rewards"]
        successes += metrics["successes"]
    n = len(successes)
    stats = {"episodes": n, "success %": 100 * sum(successes) / n, "mean return": sum(sum_rewards) / n}
    for threshold in above:
        stats[f"max reward >= {threshold:g} (%)"] = 100 * sum(r >= threshold for r in max_rewards) / n
    return stats


def over_seeds(rows: list[tuple[Path, dict]]) -> list[tuple[str, dict[str, str]]]:
    """One row per run with its ``seed<N>`` folder replaced by ``seed*``: each statistic as mean ± std."""
    groups: dict[str, list[dict]] = {}
    for path, stats in rows:
        parts = ["seed*" if re.fullmatch(r"seed\d+", part) else part for part in path.parent.parts]
        groups.setdefault(str(Path(*parts)), []).append(stats)
    merged = []
    for run, group in sorted(groups.items()):
        cells = {"seeds": str(len(group))}
        for name in group[0]:
            values = [stats[name] for stats in group]
            if name == "episodes":
                cells[name] = "/".join(f"{value:.0f}" for value in values)
                continue
            cells[name] = f"{statistics.fmean(values):.1f} ± {statistics.pstdev(values):.1f}"
        merged.append((run, cells))
    return merged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", type=Path)
    parser.add_argument("--above", nargs="*", type=float, default=[], help="max-reward thresholds to count")
    parser.add_argument("--over-seeds", action="store_true", help="one row of mean ± std per run over its seeds")
    args = parser.parse_args()
    rows = [(path, episode_stats(json.loads(path.read_text()), args.above)) for path in eval_files(args.paths)]
    if args.over_seeds:
        table = over_seeds(rows)
    else:
        table = [(str(path.parent), {name: f"{value:.0f}" if name == "episodes" else f"{value:.1f}"
                                     for name, value in stats.items()}) for path, stats in rows]
    columns = list(table[0][1])
    print("| eval run | " + " | ".join(columns) + " |")
    print("|---|" + "---:|" * len(columns))
    for run, cells in table:
        print(f"| {run} | " + " | ".join(cells.values()) + " |")


if __name__ == "__main__":
    main()
