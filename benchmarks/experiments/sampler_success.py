"""E3 (pre-registered in BENCHMARKS.md): does a faster inference setting keep a policy's success?

Two plans, each as registered. ``--plan e3`` (2026-12-24): for each checkpoint of FDP blockwise
``prop>vision`` and DP-DiT (task ``demo``: the last ones of a ``./demo.sh`` root; task ``e1-narrow-seed0``:
the validation-selected ones of a ``benchmarks.experiments.evidence`` root holding E1 ``narrow`` seed 0),
each setting (float32 DDIM 8 the reference; DDIM 8 int8, DPM-Solver++ 4 fp32 and int8, UniPC 4 int8,
DPM-Solver++ 2 int8) on the same 50 test episodes (env seeds from 1000, the default scene), against the
reference by the project's bootstrap (one training seed, each cell's episodes resampled) and the rule: it
keeps success when its interval includes 0 and its lower end is above -10 points; beside it the
per-episode paired bootstrap (``paired_episodes``).

``--plan e3-powered`` (issue 62, 2026-12-25): task ``e1-narrow``, training seeds 0-2 (E1's command, its
validation-selected checkpoints), 100 test episodes per seed (env seeds 1000-1099), the settings of
``POWERED``; the statistic pairs per seed and episode (``paired_seeds_and_episodes``: each episode's noise
is keyed by its env seed, so two settings see the same noise), and a setting keeps success when the
lower end of its 95% interval is above -10 points.

Every evaluation is ``lerobot-eval --policy.path=<checkpoint>`` with the setting's ``--policy.*`` flags.
Resumable: finished evaluations are reused.

    .venv/bin/python -m benchmarks.experiments.sampler_success --task demo --root runs/demo --out runs/e3-demo
    .venv/bin/python -m benchmarks.experiments.sampler_success --task e1-narrow-seed0 --root runs/e1-narrow --out runs/e3-e1
    .venv/bin/python -m benchmarks.experiments.sampler_success --plan e3-powered --task e1-narrow --root runs/e1-narrow --out runs/e3-powered
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.harness.bootstrap import (
    format_interval,
    format_points,
    paired_difference,
    paired_episodes,
    paired_seeds_and_episodes,
)
from benchmarks.harness.runner import Budget, Runner, Task

# The tasks (``./demo.sh``'s episodes are 200 steps; E1 keeps Metaworld's 500) and which checkpoint is
# tested (the demo's last one; E1's validation-selected one).
NARROW = Task("metaworld", "push-v3", cameras="corner2", image_size=64, priorities=("prop>vision",), placement="narrow")
TASKS = {
    "demo": Task("metaworld", "push-v3", cameras="corner2", image_size=64, priorities=("prop>vision",),
                 episode_length=200, placement="narrow"),
    "e1-narrow-seed0": NARROW,
    "e1-narrow": NARROW,
}
CHECKPOINTS = {"FDP blockwise (prop>vision)": "fdp_blockwise-prop_gt_vision", "DP-DiT (prop,vision)": "dp_dit"}
REFERENCE = "DDIM 8, fp32"


def setting(sampler: str, steps: int, quantization: str = "none", scope: str = "base", dtype: str = "float32"):
    return {"sampler": sampler, "num_inference_steps": steps, "inference_quantization": quantization,
            "int8_scope": scope, "dtype": dtype}


SETTINGS = {  # plan e3's, in its order (int8 then rounded every network: today's int8_scope=all)
    REFERENCE: setting("ddim", 8),
    "DDIM 8, int8": setting("ddim", 8, "int8", "all"),
    "DPM-Solver++ 4, fp32": setting("dpm_solver", 4),
    "DPM-Solver++ 4, int8": setting("dpm_solver", 4, "int8", "all"),
    "UniPC 4, int8": setting("unipc", 4, "int8", "all"),
    "DPM-Solver++ 2, int8": setting("dpm_solver", 2, "int8", "all"),
}
POWERED = {  # plan e3-powered's (int8 at its default scope, the residual float32, and at scope all once)
    REFERENCE: setting("ddim", 8),
    "DPM-Solver++ 4, fp32": setting("dpm_solver", 4),
    "DPM-Solver++ 4, int8": setting("dpm_solver", 4, "int8"),
    "DPM-Solver++ 4, int8 all": setting("dpm_solver", 4, "int8", "all"),
    "DPM-Solver++ 3, int8": setting("dpm_solver", 3, "int8"),
    "UniPC 4, int8": setting("unipc", 4, "int8"),
    "DDIM 8, bf16": setting("ddim", 8, dtype="bfloat16"),
}
PLANS = {  # plan -> (settings, tasks, training seeds, episodes per seed)
    "e3": (SETTINGS, ("demo", "e1-narrow-seed0"), (0,), 50),
    "e3-powered": (POWERED, ("e1-narrow",), (0, 1, 2), 100),
}
FIRST_SEED, LOWER_BOUND = 1000, -10.0


def flags(values: dict) -> tuple[str, ...]:
    return tuple(f"--policy.{key}={value}" for key, value in values.items())


def checkpoint_of(task: str, root: Path, folder: str, seed: int = 0) -> Path:
    run = root / TASKS[task].folder / "25demos" / f"seed{seed}" / folder
    if task == "demo":
        checkpoints = sorted((run / "checkpoints").glob("[0-9]*/pretrained_model"))
        if not checkpoints:
            raise FileNotFoundError(f"no checkpoint under {run}: run ./demo.sh --root {root} first")
        return checkpoints[-1]  # the demo tests its last checkpoint
    selection = run / "selection.json"  # E1's rule, applied by benchmarks.experiments.evidence
    if not selection.is_file():
        raise FileNotFoundError(f"no {selection}: run E1's command for narrow seed {seed} with --root {root} first")
    return run / "checkpoints" / json.loads(selection.read_text())["chosen"] / "pretrained_model"


def folder_of(name: str) -> str:
    return name.replace(" ", "").replace(",", "-").replace("+", "p")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plan", choices=PLANS, default="e3")
    parser.add_argument("--task", choices=TASKS, default="demo")
    parser.add_argument("--root", type=Path, required=True,
                        help="a ./demo.sh --root folder (demo) or a benchmarks.experiments.evidence --root (E1 narrow)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default: the plan's)")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    settings, tasks, plan_seeds, episodes = PLANS[args.plan]
    if args.task not in tasks:
        parser.error(f"--plan {args.plan} registers --task {' or '.join(tasks)}, not {args.task}")
    seeds = plan_seeds if args.seeds is None else tuple(args.seeds)
    runner = Runner(args.out, Budget(eval_episodes=episodes, eval_batch=25), verbose=False)
    cells = [(policy, name, seed) for seed in seeds for policy in CHECKPOINTS for name in settings]
    results: dict[tuple[str, str, int], dict] = {}

    def evaluate(policy: str, name: str, seed: int) -> None:
        checkpoint = checkpoint_of(args.task, args.root, CHECKPOINTS[policy], seed)
        out = args.out / CHECKPOINTS[policy] / folder_of(name)
        if args.plan != "e3":
            out = args.out / f"seed{seed}" / CHECKPOINTS[policy] / folder_of(name)
        results[policy, name, seed] = runner.evaluate(TASKS[args.task], checkpoint, out, "none", episodes, FIRST_SEED,
                                                      flags(settings[name]))

    runner.run_parallel(evaluate, cells, jobs=args.jobs)
    report = registered_report if args.plan == "e3" else powered_report
    rows, record = report(results, settings, seeds, episodes, args)
    (args.out / f"{args.plan}.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"{args.plan}, task {args.task}: {episodes} test episodes per seed and cell (env seeds {FIRST_SEED}-"
          f"{FIRST_SEED + episodes - 1}), default scene, training seeds {', '.join(map(str, seeds))}")
    print("\n".join(rows))


def registered_report(results, settings, seeds, episodes, args) -> tuple[list[str], list[dict]]:
    """Plan e3's table: the cell bootstrap and its rule, and the per-episode paired interval beside it."""
    rows = ["| policy | setting | success | - reference (points) | 95% CI | the plan's rule "
            "| per-episode paired 95% CI (amendment) |", "|---|---|---:|---:|---|---|---|"]
    record = []
    for policy in CHECKPOINTS:
        reference = results[policy, REFERENCE, 0]
        for name in settings:
            cell = results[policy, name, 0]
            success = cell["pc_success"]
            line = {"policy": policy, "setting": name, "pc_success": success, "successes": cell["successes"],
                    "checkpoint": str(checkpoint_of(args.task, args.root, CHECKPOINTS[policy]))}
            if name == REFERENCE:
                rows.append(f"| {policy} | {name} (reference) | {success:.0f}% | - | - | - | - |")
            else:
                diff = paired_difference({0: (success, episodes)}, {0: (reference["pc_success"], episodes)})
                low, high = diff["ci"]
                keeps = low <= 0 <= high and low > LOWER_BOUND
                per_episode = paired_episodes(cell["successes"], reference["successes"])
                p_low, p_high = per_episode["ci"]
                line.update(difference=diff["mean"], ci=[low, high], keeps_success=keeps,
                            per_episode_ci=[p_low, p_high], discordant=per_episode["discordant"])
                rows.append(f"| {policy} | {name} | {success:.0f}% | {diff['mean']:+.0f} | {low:+.0f} to {high:+.0f} "
                            f"| {'keeps success' if keeps else 'does not keep success'} "
                            f"| {p_low:+.0f} to {p_high:+.0f} ({per_episode['discordant']} discordant) |")
            record.append(line)
    return rows, record


def powered_report(results, settings, seeds, episodes, args) -> tuple[list[str], list[dict]]:
    """Plan e3-powered's table: per setting, success per seed, the difference paired per seed and episode
    with its 95% interval, the discordant episodes per seed and the rule's verdict."""
    rows = ["| policy | setting | success per seed | - reference (points) | 95% CI (paired per seed and episode) "
            "| discordant episodes per seed | the plan's rule |", "|---|---|---|---:|---|---|---|"]
    record = []
    for policy in CHECKPOINTS:
        reference = {seed: [float(s) for s in results[policy, REFERENCE, seed]["successes"]] for seed in seeds}
        for name in settings:
            outcomes = {seed: [float(s) for s in results[policy, name, seed]["successes"]] for seed in seeds}
            per_seed = " / ".join(f"{100 * sum(o) / len(o):.0f}%" for o in outcomes.values())
            line = {"policy": policy, "setting": name, "flags": list(flags(settings[name])),
                    "successes": {str(seed): o for seed, o in outcomes.items()},
                    "checkpoints": {str(seed): str(checkpoint_of(args.task, args.root, CHECKPOINTS[policy], seed))
                                    for seed in seeds}}
            if name == REFERENCE:
                rows.append(f"| {policy} | {name} (reference) | {per_seed} | - | - | - | - |")
            else:
                diff = paired_seeds_and_episodes(outcomes, reference)
                keeps = diff["ci"][0] > LOWER_BOUND
                line.update(difference=diff["mean"], ci=list(diff["ci"]), discordant=diff["discordant"],
                            keeps_success=keeps)
                rows.append(f"| {policy} | {name} | {per_seed} | {format_points(diff['mean'])} "
                            f"| {format_interval(diff['ci'])} | {' / '.join(map(str, diff['discordant']))} "
                            f"| {'keeps success' if keeps else 'not shown to keep success'} |")
            record.append(line)
    return rows, record


if __name__ == "__main__":
    main()
