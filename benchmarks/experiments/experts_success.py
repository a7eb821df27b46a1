"""Success rate of a scripted expert over seeded episodes (no rendering, recorder's seeding).

    python -m benchmarks.experiments.experts_success --env adroit --task door --episodes 50 [--seed 0] [-v]
    python -m benchmarks.experiments.experts_success --env metaworld --task all --episodes 20   # all 50 v3 tasks
    python -m benchmarks.experiments.experts_success --env metaworld --task push-v3 --placement wide
    python -m benchmarks.experiments.experts_success --env pusht --task PushT-v0 --episodes 100  # LeRobot's env, 300 steps
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from lerobot_fdp.experts import make_expert  # noqa: E402
from lerobot_fdp.scripts.record import SUITES  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="adroit")
    p.add_argument("--task", default="door")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--placement", default="default", help="narrow | default | wide | a factor")
    p.add_argument("-v", "--verbose", action="store_true", help="one line per episode")
    args = p.parse_args()
    if args.task == "all":
        from lerobot_fdp.envs.specs import METAWORLD_TASKS
        from lerobot_fdp.experts import ADROIT_EXPERTS

        rates = [success_rate(args, task) for task in (ADROIT_EXPERTS if args.env == "adroit" else METAWORLD_TASKS)]
        print(f"{args.env}: mean success {sum(rates) / len(rates):.1%} over {len(rates)} tasks, "
              f"lowest {min(rates):.0%}")
    else:
        success_rate(args, args.task)


def make_env(env: str, task: str, placement: str = "default"):
    """The env an expert is measured on: the project's (its recorder's episode length) or LeRobot's PushT
    as ``--env.type=pusht`` makes it (``PushtEnv``'s episode length), with state observations."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if env == "pusht":
            import gymnasium as gym
            import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
            from lerobot.envs.configs import PushtEnv

            return gym.make(f"gym_pusht/{task}", obs_type="state", max_episode_steps=PushtEnv().episode_length)
        if env == "adroit":
            from lerobot_fdp.envs.adroit import AdroitFDPEnv as Env
        else:
            from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv as Env
        return Env(task=task, max_episode_steps=SUITES[env][3], placement=placement)


def run_episodes(env, expert, seeds) -> list[dict]:
    """One episode of ``expert`` per seed, seeded as the recorder seeds it: ``success`` (``is_success`` at the
    episode's end) and ``max_reward`` of each, in seed order."""
    outcomes = []
    for seed in seeds:
        env.reset(seed=seed)
        expert.reset(env.unwrapped, np.random.default_rng([seed, 12345]))  # as lerobot_fdp.scripts.record.rollout
        best = -np.inf
        while True:
            _, reward, terminated, truncated, info = env.step(expert.act(env.unwrapped))
            best = max(best, float(reward))
            if terminated or truncated:
                break
        outcomes.append({"seed": seed, "success": bool(info["is_success"]), "max_reward": best,
                         "debug": expert.debug(env.unwrapped) if hasattr(expert, "debug") else ""})
    return outcomes


def success_rate(args: argparse.Namespace, task: str) -> float:
    env = make_env(args.env, task, args.placement)
    t0 = time.time()
    outcomes = run_episodes(env, make_expert(args.env, task), range(args.seed, args.seed + args.episodes))
    dt = time.time() - t0
    if args.verbose:
        for o in outcomes:
            print(f"seed {o['seed']}: success={o['success']} {o['debug']}", flush=True)
    n_ok = sum(o["success"] for o in outcomes)
    print(f"{args.env}/{task} ({args.placement} placement): success {n_ok}/{args.episodes} = {n_ok / args.episodes:.0%} "
          f"({dt / args.episodes:.2f} s/episode)", flush=True)
    env.close()
    return n_ok / args.episodes


if __name__ == "__main__":
    main()
