"""JointDeltaGuard / SafetyGuardedRobot on the MuJoCo FR3 backend."""

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lerobot_fdp.robots.fr3 import FR3, FR3Config
from lerobot_fdp.robots.fr3.fr3 import JOINT_KEYS
from lerobot_fdp.robots.safety import (
    FR3_JOINT_LOWER,
    FR3_JOINT_UPPER,
    JointDeltaGuard,
    SafetyGuardedRobot,
    SafetyStopError,
)


@pytest.fixture(scope="module")
def robot():
    r = FR3(FR3Config(backend="sim", id="test_safety", sim_cameras=[]))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture
def spy(robot, monkeypatch):
    """Record every (target, current) pair that reaches the backend."""
    sent = []
    real_command = robot.backend.command

    def command(joints, gripper):
        sent.append((np.array(joints), robot.backend.read_joints().copy()))
        real_command(joints, gripper)

    monkeypatch.setattr(robot.backend, "command", command)
    robot.reset_episode()
    return sent


def as_action(q):
    return dict(zip(JOINT_KEYS, map(float, q), strict=True))


def test_nan_and_inf_targets_refused(robot, spy, caplog):
    for bad in (np.nan, np.inf):
        robot.reset_episode()
        q = robot.read_joint_positions()
        q[2] = bad
        with caplog.at_level(logging.ERROR, "lerobot_fdp.safety"), pytest.raises(SafetyStopError):
            robot.send_action(as_action(q))
        assert "non-finite" in caplog.text
    assert spy == []


def test_out_of_limit_target_refused(robot, spy, caplog):
    robot.reset_episode(np.array([0.0, 0.0, 0.0, -0.2, 0.0, 1.5, 0.0]))
    q = robot.read_joint_positions()
    q[3] = -0.1  # FR3 joint 4 upper limit is -0.1518; only 0.1 rad from current
    with caplog.at_level(logging.ERROR, "lerobot_fdp.safety"), pytest.raises(SafetyStopError):
        robot.send_action(as_action(q))
    assert "outside FR3 joint limits" in caplog.text and "joint_4" in caplog.text
    assert spy == [] and robot.episode_failed


def test_missing_joint_key_refused(robot, spy):
    action = as_action(robot.read_joint_positions())
    del action["joint_7.pos"]
    with pytest.raises(SafetyStopError):
        robot.send_action(action)
    assert spy == []


def test_accepted_commands_logged(robot, spy, caplog):
    with caplog.at_level(logging.DEBUG, "lerobot_fdp.safety"):
        robot.send_action(as_action(robot.read_joint_positions() + 0.01))
    assert "command accepted" in caplog.text and len(spy) == 1


def test_guard_threshold_configurable():
    guard = JointDeltaGuard(threshold=0.5, lower=None, upper=None)
    guard.check(np.full(7, 0.15), np.zeros(7))  # norm 0.40 <= 0.5: accepted
    with pytest.raises(SafetyStopError):
        guard.check(np.full(7, 0.3), np.zeros(7))  # norm 0.79 > 0.5
    with pytest.raises(ValueError):
        JointDeltaGuard(threshold=0.0)


def test_wraps_any_robot(robot, spy):
    """SafetyGuardedRobot reads current joints from get_observation() of the wrapped robot."""
    wrapped = SafetyGuardedRobot(robot, JOINT_KEYS, JointDeltaGuard(threshold=0.1))
    q = robot.read_joint_positions()
    wrapped.send_action(as_action(q + 0.02))
    with pytest.raises(SafetyStopError):
        wrapped.send_action(as_action(robot.read_joint_positions() + np.r_[0.11, np.zeros(6)]))
    assert wrapped.episode_failed and len(spy) == 1
    with pytest.raises(SafetyStopError):
        wrapped.send_action(as_action(robot.read_joint_positions()))
    assert len(spy) == 1
    wrapped.reset_safety()
    wrapped.send_action(as_action(robot.read_joint_positions()))
    assert len(spy) == 2


joint_vec = st.tuples(*[st.floats(lo, hi) for lo, hi in zip(FR3_JOINT_LOWER, FR3_JOINT_UPPER, strict=True)])
step = st.lists(st.floats(-0.2, 0.2), min_size=7, max_size=7)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(current=joint_vec, delta=step)
def test_property_nothing_beyond_threshold_reaches_backend(robot, spy, current, delta):
    """Random current/target pairs: every command the backend sees is within 0.1 rad of its state."""
    robot.reset_episode(np.array(current))
    target = np.array(current) + np.array(delta)
    try:
        robot.send_action(as_action(target))
    except SafetyStopError:
        assert robot.episode_failed
    for sent, at in spy:
        assert np.linalg.norm(sent - at) <= 0.1 + 1e-12
        assert np.all(sent >= FR3_JOINT_LOWER) and np.all(sent <= FR3_JOINT_UPPER)
    spy.clear()
