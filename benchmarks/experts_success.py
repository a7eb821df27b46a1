"""Success rate of a scripted expert over seeded episodes (no rendering, recorder's seeding).

    python -m benchmarks.experts_success --env adroit --task door --episodes 50 [--seed 0] [-v]
    python -m benchmarks.experts_success --env metaworld --task all --episodes 20   # all 50 v3 tasks
    python -m benchmarks.experts_success --env metaworld --task push-v3 --placement wide
    python -m benchmarks.experts_success --env pusht --task PushT-v0 --episodes 100  # LeRobot's env, 300 steps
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


def success_rate(args: argparse.Namespace, task: str) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.env == "pusht":  # gym-pusht as LeRobot's --env.type=pusht makes it: 300 steps
            import gymnasium as gym
            import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)

            env = gym.make(f"gym_pusht/{task}", obs_type="state", max_episode_steps=300)
        else:
            if args.env == "adroit":
                from lerobot_fdp.envs.adroit import AdroitFDPEnv as Env
            else:
                from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv as Env
            env = Env(task=task, max_episode_steps=SUITES[args.env][3], placement=args.placement)
    expert = make_expert(args.env, task)
    n_ok, t0 = 0, time.time()
    for seed in range(args.seed, args.seed + args.episodes):
        env.reset(seed=seed)
        expert.reset(env.unwrapped, np.random.default_rng([seed, 12345]))  # as lerobot_fdp.scripts.record.rollout
        while True:
            _, _, terminated, truncated, info = env.step(expert.act(env.unwrapped))
            if terminated or truncated:
                break
        n_ok += bool(info["is_success"])
        if args.verbose:
            extra = expert.debug(env.unwrapped) if hasattr(expert, "debug") else ""
            print(f"seed {seed}: success={info['is_success']} {extra}", flush=True)
    dt = time.time() - t0
    print(f"{args.env}/{task} ({args.placement} placement): success {n_ok}/{args.episodes} = {n_ok / args.episodes:.0%} "
          f"({dt / args.episodes:.2f} s/episode)", flush=True)
    env.close()
    return n_ok / args.episodes


if __name__ == "__main__":
    main()
