"""FR3 robot on the MuJoCo backend: registration, observation, rollouts with the safety stop."""

import logging
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from lerobot_fdp.robots.fr3 import FR3, FR3Config
from lerobot_fdp.robots.fr3.fr3 import GRIPPER_KEY, JOINT_KEYS
from lerobot_fdp.robots.safety import SafetyStopError

N_STEPS = 40  # rollout length at 10 Hz (the paper uses 400)


@pytest.fixture(scope="module")
def robot():
    r = FR3(FR3Config(backend="sim", id="test_fr3", sim_image_height=48, sim_image_width=64))
    r.connect()
    yield r
    r.disconnect()


def smooth_policy(obs, t):
    """Scripted 'policy': drift 0.03 rad per step (Euclidean) along a fixed direction (< 0.1 rad)."""
    q = np.array([obs[k] for k in JOINT_KEYS])
    direction = np.array([1, 0.5, -1, 0.5, 1, -0.5, 1])
    dq = 0.03 * direction / np.linalg.norm(direction)
    return {**dict(zip(JOINT_KEYS, q + dq, strict=True)), GRIPPER_KEY: 0.04}


def rollout(robot, policy, n_steps, spy):
    for t in range(n_steps):
        action = policy(robot.get_observation(), t)
        robot.send_action(action)
        spy.append(t)
    return True


def test_registered_with_lerobot():
    import lerobot_fdp  # noqa: F401  (the plugin entry point)
    from lerobot.robots import make_robot_from_config
    from lerobot.robots.config import RobotConfig

    cfg = RobotConfig.get_choice_class("fr3")(backend="sim", id="reg", sim_cameras=[])
    assert isinstance(make_robot_from_config(cfg), FR3)


def test_real_backend_missing_library_names_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "franky", None)  # franky not installed
    with pytest.raises(ImportError, match=r"lerobot_policy_fdp\[fr3\]"):
        FR3(FR3Config(backend="real", id="real"))


def test_observation_has_joints_gripper_cameras(robot):
    obs = robot.get_observation()
    assert set(obs) == set(robot.observation_features)
    np.testing.assert_allclose([obs[k] for k in JOINT_KEYS], robot.config.home_joints, atol=1e-6)
    assert obs["wrist"].shape == (48, 64, 3) and obs["static"].dtype == np.uint8
    assert 0.0 <= obs[GRIPPER_KEY] <= 0.08


def test_policy_within_threshold_completes_rollout(robot):
    robot.reset_episode()
    steps = []
    assert rollout(robot, smooth_policy, N_STEPS, steps)
    assert len(steps) == N_STEPS and not robot.episode_failed
    q = robot.read_joint_positions()
    assert np.linalg.norm(q - np.array(robot.config.home_joints)) > 0.05  # the arm really moved


def test_planted_jump_halts_before_sending(robot, monkeypatch, caplog):
    robot.reset_episode()
    sent = []
    real_command = robot.backend.command
    monkeypatch.setattr(robot.backend, "command", lambda q, g: (sent.append(q), real_command(q, g)))
    jump_at = 5

    def jumpy_policy(obs, t):
        action = smooth_policy(obs, t)
        if t == jump_at:
            q = np.array([obs[k] for k in JOINT_KEYS])
            action.update(dict(zip(JOINT_KEYS, q + np.r_[0, 0.11, 0, 0, 0, 0, 0], strict=True)))
        return action

    with caplog.at_level(logging.ERROR, "lerobot_fdp.safety"), pytest.raises(SafetyStopError) as err:
        rollout(robot, jumpy_policy, N_STEPS, [])
    assert len(sent) == jump_at  # the jump itself never reached the backend
    assert robot.episode_failed and robot.backend.stopped
    assert "0.1100" in caplog.text and "episode marked failed" in caplog.text
    assert err.value.delta is not None and abs(err.value.delta[1] - 0.11) < 1e-6
    with pytest.raises(SafetyStopError):  # refuses even a harmless command until reset
        robot.send_action(dict(zip(JOINT_KEYS, robot.read_joint_positions(), strict=True)))
    assert len(sent) == jump_at
    robot.reset_episode()
    robot.send_action(dict(zip(JOINT_KEYS, robot.read_joint_positions(), strict=True)))
    assert len(sent) == jump_at + 1
