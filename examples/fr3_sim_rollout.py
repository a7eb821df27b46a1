"""Laptop rollout on the simulated FR3 with the joint-delta safety stop.

    MUJOCO_GL=egl python examples/fr3_sim_rollout.py                 # completes 400 steps
    MUJOCO_GL=egl python examples/fr3_sim_rollout.py --jump-at 50    # plants a 0.11 rad jump: halts

The scripted policy stands in for ``policy.select_action`` (one action per 10 Hz tick, i.e. the predicted
chunk executed in sequence); swap in a trained FDP with ``lerobot-rollout`` (see docs/real_robot.md).
"""

import argparse
import logging

import numpy as np

from lerobot_fdp.robots.fr3 import FR3, FR3Config
from lerobot_fdp.robots.fr3.fr3 import GRIPPER_KEY, JOINT_KEYS
from lerobot_fdp.robots.safety import SafetyStopError


def scripted_policy(obs: dict, t: int, jump_at: int | None) -> dict:
    """Sway joints 1 and 7 by 0.03 rad per step; add 0.11 rad to joint 2 at step ``jump_at``."""
    q = np.array([obs[k] for k in JOINT_KEYS])
    target = q + 0.03 * np.sign(np.sin(2 * np.pi * t / 80)) * np.r_[1, 0, 0, 0, 0, 0, 1] / np.sqrt(2)
    if t == jump_at:
        target = q + np.r_[0, 0.11, 0, 0, 0, 0, 0]
    return {**dict(zip(JOINT_KEYS, target, strict=True)), GRIPPER_KEY: 0.08 if t < 200 else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--jump-at", type=int, default=None)
    parser.add_argument("--threshold", type=float, default=0.1)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    robot = FR3(FR3Config(backend="sim", id="fr3_sim", control_hz=10, safety_threshold=args.threshold))
    with robot:
        t = 0
        try:
            for t in range(args.steps):
                robot.send_action(scripted_policy(robot.get_observation(), t, args.jump_at))
            print(f"rollout completed: {args.steps} steps, episode_failed={robot.episode_failed}")
        except SafetyStopError as stop:
            print(f"rollout HALTED at step {t} (counted as failure): {stop.reason}")


if __name__ == "__main__":
    main()
