"""The scripted two-goal reach on the simulated FR3 (``--robot.type=fr3 --robot.backend=sim``), as
``benchmarks.performance.chunk_boundaries`` measures on it and the FR3 tests record it: driven at 10 Hz by
an expert that reaches one of two joint-space goals (chosen per episode, invisible to the policy: the
chunk distribution is bimodal until the arm has committed), written as a LeRobotDataset with the robot's
own features (``observation.state``: 7 joints + gripper; ``action``: the same 8).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FPS = 10
GOAL_OFFSETS = (np.array([0.5, 0.3, 0.0, 0.35, 0.0, -0.2, 0.0]), np.array([-0.5, 0.3, 0.0, 0.35, 0.0, -0.2, 0.0]))
MAX_STEP = 0.04  # rad per control step of the expert (the guard's default threshold is 0.1)


def make_robot(cameras=(), height: int = 48, width: int = 64, safety_threshold: float = 0.1):
    from lerobot_fdp.robots.fr3.config_fr3 import FR3Config
    from lerobot_fdp.robots.fr3.fr3 import FR3

    robot = FR3(FR3Config(backend="sim", control_hz=FPS, sim_cameras=list(cameras), sim_image_height=height,
                          sim_image_width=width, safety_threshold=safety_threshold, id="fr3_sim"))
    robot.connect()
    return robot


def expert_target(q: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """A step of at most MAX_STEP per joint towards ``goal``, slowing down near it."""
    return q + np.clip(0.25 * (goal - q), -MAX_STEP, MAX_STEP)


def record(root: Path, episodes: int, steps: int, seed: int, cameras=()) -> None:
    """Demonstrations of the two-goal reach, recorded from the simulated FR3's own observations (and
    ``cameras``, 48x64, stored as images)."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    robot = make_robot(cameras)
    features = {
        **hw_to_dataset_features(robot.observation_features, "observation", use_video=False),
        **hw_to_dataset_features(robot.action_features, "action"),
    }
    dataset = LeRobotDataset.create("local/fr3_two_goal_reach", fps=FPS, features=features, root=root,
                                    robot_type="fr3", use_videos=False)
    rng = np.random.default_rng(seed)
    home = np.asarray(robot.config.home_joints)
    for episode in range(episodes):
        robot.reset_episode(home + rng.uniform(-0.05, 0.05, 7))
        goal = home + GOAL_OFFSETS[episode % 2] + rng.uniform(-0.05, 0.05, 7)
        for _ in range(steps):
            observation = robot.get_observation()
            q = np.array([observation[f"joint_{i}.pos"] for i in range(1, 8)])
            action = {f"joint_{i}.pos": float(v) for i, v in enumerate(expert_target(q, goal), start=1)}
            action["gripper.pos"] = observation["gripper.pos"]
            sent = robot.send_action(action)
            frame = {**build_dataset_frame(features, observation, "observation"),
                     **build_dataset_frame(features, sent, "action"), "task": "reach"}
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    robot.disconnect()
