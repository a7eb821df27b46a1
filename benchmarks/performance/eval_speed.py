"""Where a visual ``lerobot-eval`` spends its time on the CPU, and what the env's two savings buy.

On this machine MuJoCo renders with Mesa's llvmpipe (software), so a 64x64 frame of Metaworld's
push-v3 costs ~10-20 ms, far more than the policy's share of a step. Two things used to double that:

- ``lerobot-eval`` renders a video frame of 10 episodes every step. With ``--env.render_camera`` set
  to a policy camera and ``--env.render_size`` to the policy's image size, ``render()`` returns the
  frame the policy was just given instead of rendering a second camera (the benchmark runner does so).
- ``metaworld.MT1`` builds the task's env and resets it 50 times to draw goals; it was built once
  per env (25 per evaluation) and is now built once per process.

This script measures, in one run: the same ``lerobot-eval`` (one checkpoint, the same episodes) with
the previous video flags (``--env.render_size=48``, the suite's ``corner`` camera) and with the
runner's (videos from the policy's ``corner2`` frames), median of ``--repeats`` alternated runs;
and the cost of building an env with and without the shared benchmark. The checkpoint is a DP-DiT
trained for a few steps on two recorded demos (its episodes all run to ``--episode-length``, which
keeps every run the same length); pass ``--checkpoint`` to time another one.

    .venv/bin/python -m benchmarks.performance.eval_speed --root runs/eval-speed
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.harness.runner import BIN, ENV, Budget, Runner, Task  # noqa: E402

TASK = Task(env="metaworld", name="push-v3", cameras="corner2", image_size=64, episode_length=100)


def checkpoint_to_time(root: Path) -> Path:
    """A DP-DiT checkpoint on the task's camera (2 demos, 4 steps): recorded and trained once."""
    runner = Runner(root, Budget(steps=4, batch_size=8, warmup_steps=1, num_workers=0), verbose=False)
    data = runner.record(TASK, episodes=2, seed=0)
    return runner.train_method(TASK, data, root / "runs", "dp_dit", "prop>vision")


def eval_seconds(checkpoint: Path, out: Path, video_flags: list[str], episodes: int) -> float:
    command = [
        str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--policy.device=cpu",
        f"--env.type={TASK.env_type}", f"--env.task={TASK.name}", f"--env.cameras={TASK.cameras}",
        f"--env.image_size={TASK.image_size}", f"--env.episode_length={TASK.episode_length}", *video_flags,
        f"--eval.n_episodes={episodes}", f"--eval.batch_size={episodes}", "--eval.use_async_envs=false",
        f"--output_dir={out}",
    ]
    started = time.perf_counter()
    subprocess.run(command, env=ENV, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


def build_seconds(envs: int) -> tuple[float, float]:
    """(seconds to build ``metaworld.MT1`` for the task, seconds to build one env once it exists)."""
    import metaworld

    from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv, task_benchmark

    started = time.perf_counter()
    metaworld.MT1(TASK.name, seed=42)
    mt1 = time.perf_counter() - started
    task_benchmark(TASK.name)
    started = time.perf_counter()
    for _ in range(envs):
        MetaworldFDPEnv(TASK.name, cameras=(TASK.cameras,), image_height=64, image_width=64).close()
    return mt1, (time.perf_counter() - started) / envs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("runs/eval-speed"))
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--episodes", type=int, default=25, help="episodes per lerobot-eval, all in one batch")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--envs", type=int, default=25, help="envs of an evaluation, for the build figures")
    args = parser.parse_args()

    checkpoint = args.checkpoint or checkpoint_to_time(args.root)
    settings = {
        "videos of the suite's camera (corner, 48x48), rendered apart": ["--env.render_size=48"],
        "videos of the policy's frames (corner2, 64x64), rendered once": Runner._video_flags(TASK),
    }
    seconds: dict[str, list[float]] = {name: [] for name in settings}
    for repeat in range(args.repeats):
        for index, (name, flags) in enumerate(settings.items()):
            out = args.root / "evals" / f"setting{index}-repeat{repeat}"
            seconds[name].append(eval_seconds(checkpoint, out, flags, args.episodes))
    baseline, reused = (statistics.median(values) for values in seconds.values())
    mt1, build = build_seconds(args.envs)

    print(f"lerobot-eval, push-v3, one 64x64 camera, {args.episodes} episodes of {TASK.episode_length} steps in "
          f"one batch, median of {args.repeats}:")
    for name, values in seconds.items():
        print(f"  {name}: {statistics.median(values):.1f} s  ({', '.join(f'{v:.1f}' for v in values)})")
    print(f"  ratio: {baseline / reused:.2f}x faster with the policy's frames as videos")
    print(f"building an env: metaworld.MT1 {1e3 * mt1:.0f} ms (once per process, was once per env), the env "
          f"itself {1e3 * build:.0f} ms")
    before, after = args.envs * (mt1 + build), mt1 + args.envs * build
    print(f"  {args.envs} envs: {before:.1f} s before, {after:.1f} s now ({before / after:.2f}x)")


if __name__ == "__main__":
    main()
