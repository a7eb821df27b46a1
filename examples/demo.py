"""The main demo, end to end on the CPU: record Adroit Door demonstrations with the scripted
expert, train FDP (``prop>vision``: a proprioception base, then a block-wise vision residual) and
the DP-DiT baseline with ``lerobot-train``, evaluate the FDP base, FDP and DP-DiT with
``lerobot-eval`` on the default scene and under a visual shift, and print a success table.

    ./demo.sh                      # the defaults below (runtime: see the README)
    ./demo.sh --demos 10 --steps 300 --episodes 4   # a quick look

``demo.sh`` runs it as a module from the repository root (``python -m examples.demo``), where the
``benchmarks`` package it imports the runner from is importable.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

# The demo's heaviest step (DP-DiT's ResNet) is compute-bound: use every core for it.
os.environ.setdefault("OMP_NUM_THREADS", str(os.cpu_count() or 1))

from benchmarks.runner import LABELS, Budget, Runner, Task  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("runs/demo"))
    parser.add_argument("--env", default="adroit", choices=("adroit", "metaworld"))
    parser.add_argument("--task", default="door")
    parser.add_argument("--camera", default="top")
    parser.add_argument("--demos", type=int, default=25)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--shift", default="occlusion", choices=("color", "distractor", "occlusion"))
    args = parser.parse_args()

    started = time.time()
    budget = Budget(steps=args.steps, batch_size=32, dim_model=128, n_layers=4, n_heads=4,
                    eval_episodes=args.episodes, eval_batch=min(args.episodes, 5), num_workers=0)
    runner = Runner(args.root, budget)
    priority = "prop>vision"
    task = Task(args.env, args.task, cameras=args.camera, image_size=64, priorities=(priority,))

    print(f"[1/3] recording {args.demos} {args.task} demonstrations with the scripted expert", flush=True)
    data = runner.record(task, args.demos, seed=0)
    run_dir = args.root / task.folder / f"{args.demos}demos" / "seed0"

    print(f"[2/3] training DP-DiT and FDP ({priority}), {args.steps} steps each network", flush=True)
    checkpoints = {
        "dp_dit": runner.train_method(task, data, run_dir, "dp_dit", priority),
        "fdp_blockwise": runner.train_method(task, data, run_dir, "fdp_blockwise", priority),
    }
    fdp_config = json.loads((checkpoints["fdp_blockwise"] / "config.json").read_text())
    checkpoints = {"fdp_base": Path(fdp_config["base_source"]), **checkpoints}

    print(f"[3/3] evaluating with lerobot-eval: {args.episodes} episodes per policy and scene", flush=True)
    rows = []
    for name, checkpoint in checkpoints.items():
        for shift in ("none", args.shift):
            overall = runner.evaluate(task, checkpoint, run_dir / "eval" / f"{name}-{shift}", shift)
            rows.append((name, shift, overall["pc_success"]))

    labels = {**LABELS, "fdp_base": "FDP base (prop only)", "fdp_blockwise": f"FDP blockwise ({priority})"}
    print(f"\n{args.env} {args.task}, {args.demos} demos, {args.episodes} episodes per cell (lerobot-eval seeds from 1000)")
    print(f"| policy | default scene | {args.shift} |\n|---|---:|---:|")
    for name in checkpoints:
        cells = [f"{success:.0f}%" for n, _, success in rows if n == name]
        print(f"| {labels[name]} | {' | '.join(cells)} |")
    print(f"\nTotal wall time: {(time.time() - started) / 60:.1f} min; runs under {args.root}/")


if __name__ == "__main__":
    main()
