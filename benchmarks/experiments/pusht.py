"""E4 (pre-registered in BENCHMARKS.md): FDP ``prop>vision``, DP-DiT and LeRobot ``diffusion`` on LeRobot's own
``--env.type=pusht``, from demonstrations of the project's scripted PushT expert.

Every step is LeRobot's own: the demonstrations are recorded from ``--env.type=pusht`` through its env
processors (``lerobot_fdp.datasets.from_env``: ``observation.image`` 96x96, ``observation.state`` the agent's
position), every policy trains with ``lerobot-train`` under one budget (the runner's) and is tested with
``lerobot-eval --env.type=pusht`` at LeRobot's defaults (300 steps; a success is coverage > 95%) on the same
50 episodes (env seeds 1000-1049). The last checkpoint of each is tested. Each policy against DP-DiT:
the per-episode paired bootstrap, on success and on the episode's maximum reward (LeRobot's
``avg_max_reward``: coverage / 0.95, clipped at 1). Resumable: finished steps are reused.

    .venv/bin/python -m benchmarks.experiments.pusht --root runs/pusht --jobs 2

``--demos``, ``--steps`` and ``--episodes`` change the registered plan's numbers for a smoke run only.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.harness.bootstrap import format_interval, paired_episodes
from benchmarks.harness.methods import LABELS
from benchmarks.harness.runner import Budget, Runner, Task

TASK = Task("pusht", "PushT-v0", priorities=("prop>vision",))
PRIORITY = "prop>vision"
METHODS = ("dp_dit", "fdp_blockwise", "diffusion")  # DP-DiT is the baseline of the comparisons
RUNS = {"dp_dit": ("dp_dit",), "fdp_blockwise": ("base-prop_gt_vision", "fdp_blockwise-prop_gt_vision"),
        "diffusion": ("diffusion",)}  # the run folders of each method's networks (the base, then FDP's residual)
DEMOS, RECORD_SEED = 100, 100_000  # recorder seeds far from the test (1000-) and validation (5000-) seeds
TEST_EPISODES, TEST_SEED = 50, 1000
BUDGET = Budget(steps=2000, batch_size=32, lr=5e-4, warmup_steps=100, eval_episodes=TEST_EPISODES, eval_batch=25,
                num_workers=0)


def record(root: Path, demos: int) -> Path:
    """The demonstrations, once: ``DEMOS`` successful episodes of the scripted expert, failed rollouts
    discarded; ``recording.json`` beside them says how many rollouts it took."""
    from lerobot.envs.configs import PushtEnv

    from lerobot_fdp.datasets.from_env import record_from_env
    from lerobot_fdp.experts.pusht import PushTExpert

    data = root / "data" / f"{demos}demos"
    info = root / "data" / "recording.json"
    if info.is_file():
        return data
    started = time.time()
    recorded = record_from_env(PushtEnv(), data, demos, repo_id=f"local/{TASK.name}", expert=PushTExpert(),
                               seed=RECORD_SEED, successes_only=True)
    if recorded["episodes"] < demos:
        raise RuntimeError(f"the PushT expert wrote {recorded['episodes']} of {demos} demonstrations in "
                           f"{recorded['rollouts']} rollouts; delete {data} and look at the expert")
    info.write_text(json.dumps({**recorded, "first_seed": RECORD_SEED, "record_s": time.time() - started}, indent=1))
    return data


def expert_on_test_episodes(root: Path, episodes: int) -> dict:
    """The expert itself on the test episodes (privileged block pose, LeRobot's 300 steps): what a policy
    imitating it perfectly would reach."""
    out = root / "expert-test.json"
    if out.is_file():
        return json.loads(out.read_text())
    from benchmarks.experiments.experts_success import make_env, run_episodes
    from lerobot_fdp.experts import make_expert

    outcomes = run_episodes(make_env("pusht", TASK.name), make_expert("pusht", TASK.name),
                            range(TEST_SEED, TEST_SEED + episodes))
    successes, max_rewards = [o["success"] for o in outcomes], [o["max_reward"] for o in outcomes]
    result = {"pc_success": 100 * float(np.mean(successes)), "avg_max_reward": float(np.mean(max_rewards)),
              "successes": successes, "max_rewards": max_rewards}
    out.write_text(json.dumps(result, indent=1))
    return result


def comparison_rows(results: dict[str, dict]) -> list[str]:
    """Each policy against DP-DiT on the same episodes: success points and max-reward points."""
    baseline = results["dp_dit"]
    rows = []
    for method in METHODS[1:]:
        cells = []
        for field in ("successes", "max_rewards"):
            diff = paired_episodes(results[method][field], baseline[field])
            low, high = diff["ci"]
            words = "ahead" if low > 0 else "behind" if high < 0 else "cannot be told apart"
            cells.append(f"{diff['mean']:+.1f} ({format_interval(diff['ci'])}; {words})")
        rows.append(f"| {LABELS[method]} minus DP-DiT | {cells[0]} | {cells[1]} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--jobs", type=int, default=2, help="trainings/evaluations at once (one core each)")
    parser.add_argument("--demos", type=int, default=DEMOS)
    parser.add_argument("--steps", type=int, default=BUDGET.steps)
    parser.add_argument("--episodes", type=int, default=TEST_EPISODES)
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    budget = replace(BUDGET, steps=args.steps, eval_episodes=args.episodes)
    data = record(args.root, args.demos)
    runner = Runner(args.root, budget, verbose=False)
    results: dict[str, dict] = {}

    def unit(method: str) -> None:
        run_dir = args.root / "runs"
        checkpoint = runner.train_method(TASK, data, run_dir, method, PRIORITY)
        tested = runner.evaluate(TASK, checkpoint, run_dir / f"{method}-test")
        train_s = sum(json.loads((run_dir / run / "wall_time.json").read_text())["train_s"] for run in RUNS[method])
        results[method] = {**tested, "checkpoint": str(checkpoint), "train_s": train_s}

    runner.run_parallel(unit, [(method,) for method in METHODS], jobs=args.jobs)
    expert = expert_on_test_episodes(args.root, args.episodes)
    recording = json.loads((args.root / "data" / "recording.json").read_text())
    lines = [
        f"E4, --env.type=pusht: {args.episodes} test episodes (env seeds {TEST_SEED}-{TEST_SEED + args.episodes - 1}), "
        f"{args.demos} scripted demonstrations ({recording['rollouts']} rollouts), {budget.steps} steps at batch "
        f"{budget.batch_size} per network, one training seed",
        "",
        "| policy | success | avg max reward | train (s) |",
        "|---|---:|---:|---:|",
        *(f"| {LABELS[m]} | {results[m]['pc_success']:.0f}% | {results[m]['avg_max_reward']:.3f} "
          f"| {results[m]['train_s']:.0f} |" for m in METHODS),
        f"| the scripted expert (privileged state) | {expert['pc_success']:.0f}% | {expert['avg_max_reward']:.3f} | - |",
        "",
        "| paired per episode | success (points, 95% CI) | max reward (points, 95% CI) |",
        "|---|---|---|",
        *comparison_rows(results),
    ]
    (args.root / "results.json").write_text(json.dumps({"results": results, "expert": expert, "recording": recording},
                                                      indent=1))
    (args.root / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
