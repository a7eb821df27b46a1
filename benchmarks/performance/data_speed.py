"""What ``lerobot_fdp.datasets.delta_query`` buys a vision training on the CPU.

E1's data store the camera frames in the parquet files (``dtype: image``). For each sample LeRobot 0.6.1
reads the 2 observation steps and the 16-step action chunk through ``hf_dataset[key][indices]``, which
decodes every image column of every one of those rows: 21 PNG decodes a sample where 3 are used. The
package replaces that query (bit-identical items, ``tests/test_delta_query.py``); the environment
switch ``LEROBOT_FDP_LEROBOT_DELTA_QUERY=0`` restores LeRobot's own, which is the baseline here.

In one run, alternating the two: ``LeRobotDataset.__getitem__`` per sample on E1's task (push-v3, wide
placement, one 64x64 camera, ``--demos`` recorded demonstrations, FDP's delta timestamps), median of
``--repeats``; then ``lerobot-train`` of DP-DiT at E1's budget (batch 32, in-process loading, one torch
thread) for ``--steps`` steps (``--train-repeats`` runs each): its wall time, LeRobot's own ``data_s`` and
``updt_s`` per step, and whether the trained weights are the same bit for bit.

    .venv/bin/python -m benchmarks.performance.data_speed --root runs/data-speed
"""

from __future__ import annotations

import argparse
import hashlib
import os
import random
import re
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.harness import runner as runner_module  # noqa: E402
from benchmarks.harness.runner import Budget, Runner, Task  # noqa: E402
from lerobot_fdp.datasets import delta_query  # noqa: E402

TASK = Task(env="metaworld", name="push-v3", cameras="corner2", image_size=64, placement="wide")
SETTINGS = {"LeRobot 0.6.1's query": "0", "lerobot_fdp's delta query": "1"}


def delta_timestamps(root: Path) -> dict[str, list[float]]:
    """FDP's (and DP-DiT's) observation history and action chunk, as ``lerobot-train`` resolves them."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_fdp.policy import FDPConfig

    return resolve_delta_timestamps(FDPConfig(), LeRobotDatasetMetadata("local/data-speed", root=root))


def sample_ms(root: Path, switch: str, samples: int) -> float:
    """Milliseconds per ``__getitem__`` over ``samples`` random indices (the same ones for each setting)."""
    from lerobot.datasets import LeRobotDataset

    os.environ[delta_query.ENV_SWITCH] = switch
    delta_query.install()
    dataset = LeRobotDataset("local/data-speed", root=root, delta_timestamps=delta_timestamps(root))
    indices = random.Random(0).sample(range(len(dataset)), min(samples, len(dataset)))
    dataset[indices[0]]  # the fast query formats the numeric columns once per dataset
    started = time.perf_counter()
    for index in indices:
        dataset[index]
    return 1e3 * (time.perf_counter() - started) / len(indices)


def train(runner: Runner, data: Path, run_dir: Path, switch: str) -> tuple[float, float, float]:
    """(wall seconds, data_s, updt_s) of one DP-DiT ``lerobot-train`` with the query ``switch``."""
    runner_module.ENV[delta_query.ENV_SWITCH] = switch
    started = time.perf_counter()
    runner.train_method(TASK, data, run_dir, "dp_dit", "prop>vision")
    wall = time.perf_counter() - started
    log = (run_dir / "dp_dit.train.log").read_text()
    updt_s, data_s = map(float, re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", log)[-1])  # the last log line
    return wall, data_s, updt_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("runs/data-speed"))
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--samples", type=int, default=200, help="__getitem__ calls per setting and repeat")
    parser.add_argument("--steps", type=int, default=100, help="lerobot-train steps per run (LeRobot logs every 100)")
    parser.add_argument("--repeats", type=int, default=3, help="__getitem__ measurements per setting")
    parser.add_argument("--train-repeats", type=int, default=1, help="lerobot-train runs per setting")
    args = parser.parse_args()

    budget = Budget(steps=args.steps, batch_size=32, warmup_steps=10, lr=5e-4, num_workers=0)
    runner = Runner(args.root, budget, verbose=False)
    data = runner.record(TASK, episodes=args.demos, seed=0)

    per_sample: dict[str, list[float]] = {name: [] for name in SETTINGS}
    for _ in range(args.repeats):
        for name, switch in SETTINGS.items():
            per_sample[name].append(sample_ms(data, switch, args.samples))
    trained: dict[str, list[tuple[float, float, float]]] = {name: [] for name in SETTINGS}
    for repeat in range(args.train_repeats):
        for index, (name, switch) in enumerate(SETTINGS.items()):
            trained[name].append(train(runner, data, args.root / "runs" / f"setting{index}-repeat{repeat}", switch))

    print(f"push-v3 (wide), corner2 64x64, {args.demos} demos; the two settings alternated (medians)")
    print(f"LeRobotDataset.__getitem__, {args.samples} random samples, {args.repeats} repeats:")
    for name, values in per_sample.items():
        print(f"  {name}: {statistics.median(values):.2f} ms/sample  ({', '.join(f'{v:.2f}' for v in values)})")
    baseline, fast = (statistics.median(v) for v in per_sample.values())
    print(f"  ratio: {baseline / fast:.1f}x")
    print(f"lerobot-train DP-DiT, {args.steps} steps, batch 32, num_workers 0, {args.train_repeats} run(s) each "
          "(wall time includes start-up):")
    for name, runs in trained.items():
        wall, data_s, updt_s = (statistics.median(column) for column in zip(*runs, strict=True))
        print(f"  {name}: {wall:.1f} s wall, data_s {data_s:.3f}, updt_s {updt_s:.3f} per step")
    (wall0, data0, updt0), (wall1, data1, updt1) = (
        tuple(statistics.median(column) for column in zip(*runs, strict=True)) for runs in trained.values())
    print(f"  ratio: wall {wall0 / wall1:.2f}x, data_s {data0 / data1:.1f}x, "
          f"data_s + updt_s {(data0 + updt0) / (data1 + updt1):.2f}x")
    weights = {hashlib.sha256(path.read_bytes()).hexdigest()[:16]
               for path in (args.root / "runs").glob("setting*-repeat*/dp_dit/checkpoints/last/pretrained_model/"
                                                     "model.safetensors")}
    print(f"  the {2 * args.train_repeats} trained models' model.safetensors: "
          f"{'identical' if len(weights) == 1 else 'differ'} ({', '.join(sorted(weights))})")


if __name__ == "__main__":
    main()
