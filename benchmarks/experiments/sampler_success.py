"""E3 (pre-registered in BENCHMARKS.md): does a faster inference setting keep a policy's success?

For each checkpoint of FDP blockwise ``prop>vision`` and DP-DiT (task ``demo``: the last ones of a
``./demo.sh`` root; task ``e1-narrow-seed0``: the validation-selected ones of a ``benchmarks.experiments.evidence`` root
holding E1 ``narrow`` seed 0), each setting of the plan (float32 DDIM 8 the reference; DDIM 8 int8, DPM-Solver++ 4 fp32 and int8, UniPC 4 int8, DPM-Solver++ 2
int8) is evaluated with ``lerobot-eval`` on the same 50 test episodes (env seeds from 1000, the default
scene). Each setting against the reference: the project's bootstrap (``benchmarks/harness/bootstrap.py``; one
training seed, so each cell's episodes are resampled) and the plan's rule: it keeps success when its
interval includes 0 and its lower end is above -10 points. Beside it, the amendment's secondary
statistic: the per-episode paired bootstrap (``paired_episodes``) over the same episodes. Resumable:
finished evaluations are reused.

    .venv/bin/python -m benchmarks.experiments.sampler_success --task demo --root runs/demo --out runs/e3-demo
    .venv/bin/python -m benchmarks.experiments.sampler_success --task e1-narrow-seed0 --root runs/e1-narrow-seed0 --out runs/e3-e1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.harness.bootstrap import paired_difference, paired_episodes
from benchmarks.harness.runner import Budget, Runner, Task

# The two tasks of the plan: how each was trained (``./demo.sh``'s episodes are 200 steps; E1 keeps
# Metaworld's 500) and which checkpoint is tested (the demo's last one; E1's validation-selected one).
TASKS = {
    "demo": Task("metaworld", "push-v3", cameras="corner2", image_size=64, priorities=("prop>vision",),
                 episode_length=200, placement="narrow"),
    "e1-narrow-seed0": Task("metaworld", "push-v3", cameras="corner2", image_size=64, priorities=("prop>vision",),
                            placement="narrow"),
}
CHECKPOINTS = {"FDP blockwise (prop>vision)": "fdp_blockwise-prop_gt_vision", "DP-DiT (prop,vision)": "dp_dit"}
REFERENCE = "DDIM 8, fp32"
SETTINGS = {  # the plan's, in its order
    REFERENCE: ("ddim", 8, "none"),
    "DDIM 8, int8": ("ddim", 8, "int8"),
    "DPM-Solver++ 4, fp32": ("dpm_solver", 4, "none"),
    "DPM-Solver++ 4, int8": ("dpm_solver", 4, "int8"),
    "UniPC 4, int8": ("unipc", 4, "int8"),
    "DPM-Solver++ 2, int8": ("dpm_solver", 2, "int8"),
}
EPISODES, FIRST_SEED, LOWER_BOUND = 50, 1000, -10.0


def flags(setting: str) -> tuple[str, ...]:
    sampler, steps, quantization = SETTINGS[setting]
    return (f"--policy.sampler={sampler}", f"--policy.num_inference_steps={steps}",
            f"--policy.inference_quantization={quantization}")


def checkpoint_of(task: str, root: Path, folder: str) -> Path:
    run = root / TASKS[task].folder / "25demos" / "seed0" / folder
    if task == "demo":
        checkpoints = sorted((run / "checkpoints").glob("[0-9]*/pretrained_model"))
        if not checkpoints:
            raise FileNotFoundError(f"no checkpoint under {run}: run ./demo.sh --root {root} first")
        return checkpoints[-1]  # the demo tests its last checkpoint
    selection = run / "selection.json"  # E1's rule, applied by benchmarks.experiments.evidence
    if not selection.is_file():
        raise FileNotFoundError(f"no {selection}: run E1's command for narrow seed 0 with --root {root} first")
    return run / "checkpoints" / json.loads(selection.read_text())["chosen"] / "pretrained_model"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=TASKS, default="demo")
    parser.add_argument("--root", type=Path, required=True,
                        help="a ./demo.sh --root folder (demo) or a benchmarks.experiments.evidence --root (e1-narrow-seed0)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    runner = Runner(args.out, Budget(eval_episodes=EPISODES, eval_batch=25), verbose=False)
    cells = [(policy, setting) for policy in CHECKPOINTS for setting in SETTINGS]
    results: dict[tuple[str, str], dict] = {}

    def evaluate(policy: str, setting: str) -> None:
        checkpoint = checkpoint_of(args.task, args.root, CHECKPOINTS[policy])
        out = args.out / CHECKPOINTS[policy] / setting.replace(" ", "").replace(",", "-").replace("+", "p")
        results[policy, setting] = runner.evaluate(TASKS[args.task], checkpoint, out, "none", EPISODES, FIRST_SEED,
                                                   flags(setting))

    runner.run_parallel(evaluate, cells, jobs=args.jobs)
    rows, record = [], []
    for policy in CHECKPOINTS:
        reference = results[policy, REFERENCE]
        for setting in SETTINGS:
            success = results[policy, setting]["pc_success"]
            line = {"policy": policy, "setting": setting, "pc_success": success,
                    "successes": results[policy, setting]["successes"],
                    "checkpoint": str(checkpoint_of(args.task, args.root, CHECKPOINTS[policy]))}
            if setting == REFERENCE:
                rows.append(f"| {policy} | {setting} (reference) | {success:.0f}% | - | - | - | - |")
            else:
                diff = paired_difference({0: (success, EPISODES)}, {0: (reference["pc_success"], EPISODES)})
                low, high = diff["ci"]
                keeps = low <= 0 <= high and low > LOWER_BOUND
                per_episode = paired_episodes(results[policy, setting]["successes"], reference["successes"])
                p_low, p_high = per_episode["ci"]
                line.update(difference=diff["mean"], ci=[low, high], keeps_success=keeps,
                            per_episode_ci=[p_low, p_high], discordant=per_episode["discordant"])
                rows.append(f"| {policy} | {setting} | {success:.0f}% | {diff['mean']:+.0f} | {low:+.0f} to {high:+.0f} "
                            f"| {'keeps success' if keeps else 'does not keep success'} "
                            f"| {p_low:+.0f} to {p_high:+.0f} ({per_episode['discordant']} discordant) |")
            record.append(line)
    (args.out / "e3.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"E3, task {args.task}: {EPISODES} test episodes per cell (env seeds {FIRST_SEED}-{FIRST_SEED + EPISODES - 1}), "
          "default scene, one training seed")
    print("| policy | setting | success | - reference (points) | 95% CI | the plan's rule "
          "| per-episode paired 95% CI (amendment) |\n|---|---|---:|---:|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
