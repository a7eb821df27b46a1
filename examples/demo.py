"""The main demo, end to end on the CPU: record Metaworld push demonstrations with the scripted
expert (puck and goal in a narrow placement range, one 64x64 camera), train FDP ``prop>vision`` (a
proprioception base, then a block-wise vision residual over the frozen base) and the DP-DiT
baseline with ``lerobot-train``, evaluate the FDP base alone, FDP and DP-DiT with ``lerobot-eval``
on the default scene and under camera occlusion, and print a success table.

Why this task: the paper finds that prioritising proprioception pays when the objects' placement
range is small and the motions repetitive, and that the prop-first factorisation keeps working when
the camera is disturbed. ``--placement narrow`` (a quarter of push-v3's range) is that regime, and
it is learnable within the demo's budget on two CPU cores.

    ./demo.sh                                  # the defaults below (runtime: see the README)
    ./demo.sh --steps 200 --episodes 4         # a quick look at the pipeline
    ./demo.sh --equal-updates                  # + DP-DiT at twice the steps: FDP's total updates

At ``--steps`` per network FDP has had twice DP-DiT's updates (``--steps`` for the base, as many for
the residual over it); ``--equal-updates`` adds a DP-DiT row trained for ``2 x --steps``, the same
total.

DP-DiT's and FDP's pipelines (training, then their evaluations) run side by side, one core each.
Progress (recording, each training with its loss and the time left, each evaluation) is printed as
it goes; every command's full output is in the ``.log`` file beside its run folder under ``--root``.
``demo.sh`` runs this as a module from the repository root (``python -m examples.demo``), where the
``benchmarks`` package it imports the runner from is importable.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import time
from concurrent.futures import Future
from pathlib import Path

# DP-DiT and FDP train side by side, one core each with in-process data loading: on 2 cores that
# is ~1.5x the throughput of one run at a time with two threads and loader workers.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from benchmarks.harness.methods import LABELS  # noqa: E402
from benchmarks.harness.runner import Budget, Runner, Task  # noqa: E402

PROGRESS_BAR = re.compile(r"(\d+)/(\d+) \[([\d:]+)<([\d:?]+)")  # tqdm: "n/total [elapsed<left"
TRAIN_LOSS = re.compile(r"step:\S+ .*loss:([\d.]+)")  # lerobot-train's log line


class ProgressPrinter:
    """Turns the steps' output into a few lines: one per 20% of the bars that measure a whole step
    (the recorder's episodes, lerobot-train's steps, lerobot-eval's batches), with the latest loss."""

    UNITS = (("Training", "steps"), ("Stepping through eval batches", "evaluation batches"), ("success=", "episodes"))

    def __init__(self, every_percent: int = 20):
        self.every = every_percent
        self.shown: dict[str, int] = {}
        self.loss: dict[str, str] = {}

    def __call__(self, label: str, line: str) -> None:
        if loss := TRAIN_LOSS.search(line):
            self.loss[label] = loss.group(1)
        bar = PROGRESS_BAR.search(line)
        unit = next((unit for marker, unit in self.UNITS if marker in line), None)
        if not bar or not unit:  # inner bars (an episode's env steps, datasets' maps) are left to the log
            return
        done, total, elapsed, left = bar.groups()
        percent = 100 * int(done) // max(int(total), 1)
        mark = percent // self.every * self.every
        if mark <= self.shown.get(label, -1):
            return
        self.shown[label] = mark
        loss = f", loss {self.loss[label]}" if label in self.loss else ""
        print(f"      {label}: {done}/{total} {unit}{loss}, {elapsed} elapsed, ~{left} left", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("runs/demo"))
    parser.add_argument("--env", default="metaworld", choices=("adroit", "metaworld"))
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--placement", default="narrow", help="narrow | default | wide | a factor")
    parser.add_argument("--camera", default="corner2")
    parser.add_argument("--demos", type=int, default=25)
    parser.add_argument("--steps", type=int, default=450)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--episode-length", type=int, default=200,
                        help="steps before an episode counts as failed (the expert needs ~60 on narrow push)")
    parser.add_argument("--shift", default="occlusion", choices=("color", "distractor", "occlusion", "blackout"))
    parser.add_argument("--equal-updates", action="store_true",
                        help="also train DP-DiT for 2 x --steps: as many updates as FDP's base and residual together")
    args = parser.parse_args()

    started = time.time()
    budget = Budget(steps=args.steps, batch_size=32, dim_model=128, n_layers=4, n_heads=4, lr=5e-4,
                    warmup_steps=min(50, args.steps // 5), eval_episodes=args.episodes,
                    eval_batch=min(args.episodes, 20), num_workers=0)
    runner = Runner(args.root, budget, verbose=False, progress=ProgressPrinter())
    twice = Runner(args.root, dataclasses.replace(budget, steps=2 * args.steps, warmup_steps=min(50, 2 * args.steps // 5)),
                   verbose=False, progress=runner.progress)
    priority = "prop>vision"
    task = Task(args.env, args.task, cameras=args.camera, image_size=64, priorities=(priority,),
                episode_length=args.episode_length, placement=args.placement)

    def phase(text: str) -> None:
        print(f"[{(time.time() - started) / 60:4.1f} min] {text}", flush=True)

    phase(f"recording {args.demos} {args.task} demonstrations ({args.placement} placement) with the scripted expert")
    data = runner.record(task, args.demos, seed=0)
    frames = json.loads((data / "meta" / "info.json").read_text())["total_frames"]
    run_dir = args.root / task.folder / f"{args.demos}demos" / "seed0"

    shifts = ("none", args.shift)
    rows: dict[tuple[str, str], str] = {}

    def evaluate(name: str, checkpoint: Path, shift: str) -> None:
        scene = "the default scene" if shift == "none" else f"the {shift} shift"
        phase(f"lerobot-eval: {name} on {scene}, {args.episodes} episodes")
        overall = runner.evaluate(task, checkpoint, run_dir / "eval" / f"{name}-{shift}", shift)  # same seeds
        rows[name, shift] = f"{overall['pc_success']:.0f}%"
        phase(f"{name} on {scene}: {rows[name, shift]} success")

    dp_dit_checkpoint: Future[Path] = Future()

    def dp_dit() -> None:
        try:
            dp_dit_checkpoint.set_result(runner.train_method(task, data, run_dir, "dp_dit", priority))
        except BaseException as error:
            dp_dit_checkpoint.set_exception(error)
            raise
        evaluate("dp_dit", dp_dit_checkpoint.result(), "none")

    def fdp() -> None:
        checkpoint = runner.train_method(task, data, run_dir, "fdp_blockwise", priority)
        base = Path(json.loads((checkpoint / "config.json").read_text())["base_source"])
        evaluate("fdp_base", base, "none")  # it reads no image: a camera shift leaves its episodes as they were
        for shift in shifts:
            evaluate("fdp_blockwise", checkpoint, shift)
        # FDP's two networks train faster than DP-DiT's ResNet: this core then takes DP-DiT's other scene
        evaluate("dp_dit", dp_dit_checkpoint.result(), args.shift)

    phase(f"training, side by side on one core each, {args.steps} steps at batch 32 over {frames} frames: DP-DiT "
          f"(prop + vision jointly) and FDP {priority} (the proprioception base, then the vision residual over it)")
    runner.run_parallel(lambda unit: unit(), [(dp_dit,), (fdp,)], jobs=2)
    rows["fdp_base", args.shift] = f"{rows['fdp_base', 'none']} (reads no image)"
    names = ["fdp_base", "dp_dit", "fdp_blockwise"]
    if args.equal_updates:
        phase(f"training DP-DiT for {2 * args.steps} steps: as many updates as FDP's base and residual together")
        checkpoint = twice.train_method(task, data, run_dir / f"equal-updates-{2 * args.steps}", "dp_dit", priority)
        runner.run_parallel(lambda shift: evaluate("dp_dit_2x", checkpoint, shift), [(s,) for s in shifts], jobs=2)
        names.insert(2, "dp_dit_2x")

    labels = {**LABELS, "fdp_base": f"FDP base alone (prop only), {args.steps} updates",
              "dp_dit": f"DP-DiT, {args.steps} updates", "dp_dit_2x": f"DP-DiT, {2 * args.steps} updates",
              "fdp_blockwise": f"FDP blockwise ({priority}), {args.steps} base + {args.steps} residual updates"}
    print(f"\n{args.env} {args.task}, {args.placement} placement, {args.demos} demos, {args.steps} steps per network, "
          f"{args.episodes} lerobot-eval episodes of at most {args.episode_length} steps per cell "
          f"(env seeds from {budget.test_seed})")
    print(f"| policy | default scene | {args.shift} |\n|---|---:|---:|")
    for name in names:
        print(f"| {labels[name]} | {rows[name, 'none']} | {rows[name, args.shift]} |")
    print(f"\nTotal wall time: {(time.time() - started) / 60:.1f} min; runs and logs under {args.root}/")


if __name__ == "__main__":
    main()
