"""A camera that fails for a long stretch (``--env.shift=blackout``): FDP falling back to its base
against FDP acting on the black frames (the paper's FDP) and DP-DiT, which has no base to fall back to.

Reuses the trained units of an evidence root (``benchmarks.experiments.evidence``: the checkpoint each unit's
selection rule chose) and evaluates, on the test episodes of that root (50 from env seed 1000):

| cell | policy | --env.shift | --policy.on_deprioritized_failure / flags |
|---|---|---|---|
| dp_dit | DP-DiT (`prop,vision`) | blackout | (one group: nothing to fall back to) |
| fdp_ignore | FDP blockwise `prop>vision` | blackout | ignore (the paper's FDP) |
| fdp_base | FDP blockwise `prop>vision` | blackout | base (the default) |
| fdp_base_default_scene | FDP blockwise `prop>vision` | none | base: does the fallback fire without a failure? |
| base_alone | the same FDP, `--policy.residual_scale=0` | none | the base alone (blind to the camera) |

and counts the chunks that acted on the base alone (the policy's ``FDP fallback total`` log line).
The default-scene success of DP-DiT and FDP are that root's own test cells (same episodes).

    .venv/bin/python -m benchmarks.experiments.fallback --root benchmarks/results/push-v3-vision-narrow --task push-v3 \\
        --placement narrow --cameras corner2 --image-size 64 --demos 25 --seed 0 --jobs 2

Writes ``<root>/fallback-seed<seed>.json`` and ``.md`` (the evaluations run under ``<root>/fallback/``).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from benchmarks.harness.bootstrap import paired_difference
from benchmarks.harness.runner import Budget, Runner, Task

CELLS = {  # name: (run folder, shift, on_deprioritized_failure, extra policy flags)
    "dp_dit": ("dp_dit", "blackout", "ignore", ()),
    "fdp_ignore": ("fdp_blockwise-prop_gt_vision", "blackout", "ignore", ()),
    "fdp_base": ("fdp_blockwise-prop_gt_vision", "blackout", "base", ()),
    "fdp_base_default_scene": ("fdp_blockwise-prop_gt_vision", "none", "base", ()),
    "base_alone": ("fdp_blockwise-prop_gt_vision", "none", "ignore", ("--policy.residual_scale=0",)),
}
DEFAULT_SCENE = {"dp_dit": "dp_dit--none", "fdp": "fdp_blockwise-prop_gt_vision-none"}  # the root's test cells


def fallback_count(log: Path) -> tuple[int, int]:
    """(chunks on the base alone, chunks) from the policy's last ``FDP fallback total`` line; (0, 0)
    when it logged none (no failure seen)."""
    found = re.findall(r"FDP fallback total: (\d+) of (\d+) chunks", log.read_text()) if log.exists() else []
    return tuple(map(int, found[-1])) if found else (0, 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="an evidence root with trained units")
    parser.add_argument("--env", default="metaworld", choices=("adroit", "metaworld"))
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--placement", default="default")
    parser.add_argument("--cameras", default="corner2")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--demos", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=Budget.eval_episodes)
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args()

    task = Task(args.env, args.task, args.cameras, args.image_size, placement=args.placement)
    run_dir = args.root / task.folder / f"{args.demos}demos" / f"seed{args.seed}"
    out_root = args.root / "fallback"
    results = {}

    def evaluate(name: str) -> None:
        run, shift, mode, flags = CELLS[name]
        checkpoint = run_dir / run / "checkpoints" / json.loads((run_dir / run / "selection.json").read_text())["chosen"]
        runner = Runner(args.root, Budget(eval_episodes=args.episodes, on_deprioritized_failure=mode))
        out = out_root / f"seed{args.seed}" / name
        overall = runner.evaluate(task, checkpoint / "pretrained_model", out, shift, policy_flags=flags)
        fell_back, chunks = fallback_count(out.parent / f"{out.name}.eval.log")
        results[name] = {"run": run, "shift": shift, "on_deprioritized_failure": mode, "flags": list(flags),
                         "success": overall["pc_success"], "successes": [int(s) for s in overall["successes"]],
                         "fallback_chunks": fell_back, "chunks": chunks}
        print(f"{name}: {overall['pc_success']:.1f}% ({fell_back} of {chunks} chunks on the base alone)", flush=True)

    Runner(args.root, Budget()).run_parallel(evaluate, [(name,) for name in CELLS], jobs=args.jobs)
    for label, folder in DEFAULT_SCENE.items():
        info = run_dir / "eval" / folder / "eval_info.json"
        if info.exists():
            overall = json.loads(info.read_text())
            successes = [int(s) for t in overall["per_task"] for s in t["metrics"]["successes"]]
            results[f"{label}_default_scene"] = {"success": overall["overall"]["pc_success"], "successes": successes}
    (args.root / f"fallback-seed{args.seed}.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = ["| cell | shift | mode | success | chunks on the base alone |", "|---|---|---|---:|---:|"]
    for name, row in results.items():
        chunks = f"{row['fallback_chunks']} / {row['chunks']}" if "chunks" in row else ""
        lines.append(f"| {name} | {row.get('shift', 'none')} | {row.get('on_deprioritized_failure', '')} "
                     f"| {row['success']:.1f}% | {chunks} |")
    lines.append("")
    for a, b in (("fdp_base", "fdp_ignore"), ("fdp_base", "dp_dit")):
        rate = {name: {args.seed: (results[name]["success"], len(results[name]["successes"]))} for name in (a, b)}
        diff = paired_difference(rate[a], rate[b])
        low, high = diff["ci"]
        lines.append(f"{a} - {b}: {diff['mean']:+.1f} points, 95% interval {low:+.1f} to {high:+.1f} "
                     f"(episodes resampled; training seed {args.seed} only).")
    (args.root / f"fallback-seed{args.seed}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
