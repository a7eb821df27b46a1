"""Does an episode's outcome depend on the eval batch size? ``lerobot-eval`` of one checkpoint on the same
episodes (env seeds ``--seed`` onwards) at several ``--eval.batch_size`` values, outcome by outcome.

Each chunk's noise is keyed by its episode's env seed (``lerobot_fdp.policy.episode_noise``), so the same
episode should end the same at any batch size, up to the float32 rounding of batched matmuls. Before,
the noise came from the global RNG in batch order (the demo's FDP checkpoint scored 16 of 20 episodes
at batch 20 and 7 of the same 20 at batch 25).

    .venv/bin/python -m benchmarks.experiments.batch_invariance \\
        --policy-path runs/demo/push-v3-corner264-len200-narrow/25demos/seed0/fdp_blockwise-prop_gt_vision/checkpoints/last/pretrained_model \\
        --out runs/batch-invariance --episodes 25 --batch-sizes 1 5 25 -- \\
        --env.type=fdp_metaworld --env.task=push-v3 --env.cameras=corner2 --env.image_size=64 \\
        --env.placement=narrow --env.episode_length=200

Resumable: an evaluation whose ``eval_info.json`` exists is reused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def evaluate(policy_path: str, out: Path, episodes: int, batch_size: int, seed: int, env_flags: list[str]) -> list[bool]:
    """Per-episode successes (in seed order) of one ``lerobot-eval`` run, reused if it exists."""
    info = out / "eval_info.json"
    if not info.exists():
        command = [
            str(BIN / "lerobot-eval"), f"--policy.path={policy_path}", "--policy.device=cpu", *env_flags,
            f"--eval.n_episodes={episodes}", f"--eval.batch_size={batch_size}", "--eval.use_async_envs=false",
            f"--seed={seed}", f"--output_dir={out}",
        ]
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
        log = out.parent / f"{out.name}.eval.log"
        out.parent.mkdir(parents=True, exist_ok=True)
        with log.open("w") as stream:
            subprocess.run(command, check=True, stdout=stream, stderr=subprocess.STDOUT, env=env)
    per_task = json.loads(info.read_text())["per_task"]
    return [bool(success) for task in per_task for success in task["metrics"]["successes"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 5, 25])
    parser.add_argument("--seed", type=int, default=1000, help="the first episode's env seed (lerobot-eval's --seed)")
    parser.add_argument("env_flags", nargs=argparse.REMAINDER, help="after --: lerobot-eval's --env.* flags")
    args = parser.parse_args()
    env_flags = [flag for flag in args.env_flags if flag != "--"]
    outcomes = {
        size: evaluate(args.policy_path, args.out / f"batch{size}", args.episodes, size, args.seed, env_flags)
        for size in args.batch_sizes
    }
    reference = outcomes[args.batch_sizes[-1]]
    rows = ["| batch size | successes | episodes whose outcome differs from batch size "
            f"{args.batch_sizes[-1]}'s |", "|---:|---:|---|"]
    for size, successes in outcomes.items():
        differ = [args.seed + i for i, (a, b) in enumerate(zip(successes, reference, strict=True)) if a != b]
        rows.append(f"| {size} | {sum(successes)} of {len(successes)} | {', '.join(map(str, differ)) or 'none'} |")
    table = "\n".join(rows)
    (args.out / "results.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
