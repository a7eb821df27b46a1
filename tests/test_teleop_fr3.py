"""FR3 teleoperators (SpaceMouse / keyboard -> differential IK -> joint targets), fake input devices only."""

import os
import sys
import types

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

import lerobot_fdp.teleoperators  # noqa: F401  (registers fr3_spacemouse / fr3_keyboard)
from lerobot_fdp.robots.fr3 import FR3, FR3Config
from lerobot_fdp.robots.fr3.fr3 import GRIPPER_KEY, JOINT_KEYS
from lerobot_fdp.robots.safety import FR3_JOINT_LOWER, FR3_JOINT_UPPER
from lerobot_fdp.teleoperators import fr3_teleop
from lerobot_fdp.teleoperators.fr3_teleop import FR3Keyboard, FR3SpaceMouse, JointTargetIK


class FakeSpaceMouse:
    """Stands in for the device object ``pyspacemouse.open()`` returns; replays scripted states."""

    def __init__(self, states):
        self.states, self.n, self.closed = list(states), 0, False

    def read(self):
        state = self.states[min(self.n, len(self.states) - 1)]
        self.n += 1
        return state

    def close(self):
        self.closed = True


def sm_state(x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0, buttons=(0, 0)):
    return types.SimpleNamespace(t=0.0, x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw, buttons=list(buttons))


@pytest.fixture
def fake_pyspacemouse(monkeypatch):
    """Install a fake ``pyspacemouse`` module (the import boundary); returns the list of opened devices."""
    opened = []
    module = types.ModuleType("pyspacemouse")
    module.AxisConvention = types.SimpleNamespace(ROS="ros")
    module.script = [sm_state()]

    def open_(**kwargs):
        opened.append((kwargs, FakeSpaceMouse(module.script)))
        return opened[-1][1]

    module.open = open_
    monkeypatch.setitem(sys.modules, "pyspacemouse", module)
    return module, opened


def make(cls, cfg_cls=None, **kw):
    from lerobot.teleoperators import make_teleoperator_from_config
    from lerobot.teleoperators.config import TeleoperatorConfig

    cfg = TeleoperatorConfig.get_choice_class(cls)(id="test", **kw)
    return make_teleoperator_from_config(cfg)


def test_registered_and_built_by_lerobot_factory():
    assert isinstance(make("fr3_spacemouse"), FR3SpaceMouse)
    assert isinstance(make("fr3_keyboard"), FR3Keyboard)
    teleop = make("fr3_spacemouse")
    assert teleop.action_features == FR3(FR3Config(backend="sim", id="x", sim_cameras=[])).action_features


def test_missing_pyspacemouse_names_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)  # makes `import pyspacemouse` raise ImportError
    teleop = make("fr3_spacemouse")
    with pytest.raises(ImportError, match=r"pip install lerobot_policy_fdp\[teleop\]"):
        teleop.connect()
    assert not teleop.is_connected


def test_ik_moves_tcp_along_commanded_axis():
    ik = JointTargetIK(max_joint_step=0.05)
    home = np.array(FR3Config(backend="sim").home_joints)
    p0 = ik.tcp_position(home)
    for axis in range(3):
        q = home.copy()
        twist = np.zeros(6)
        twist[axis] = 0.05
        for _ in range(30):  # 1 s at 30 Hz
            q = ik.step(q, twist, 1 / 30)
        moved = ik.tcp_position(q) - p0
        assert moved[axis] == pytest.approx(0.05, abs=0.01)
        assert np.abs(np.delete(moved, axis)).max() < 0.005


def test_spacemouse_produces_capped_joint_targets_and_gripper(fake_pyspacemouse):
    module, opened = fake_pyspacemouse
    module.script = [sm_state(x=1.0, z=-1.0, yaw=1.0, buttons=(1, 0))] * 20 + [sm_state(buttons=(0, 1))]
    teleop = make("fr3_spacemouse", max_joint_speed=0.6)  # 0.02 rad per tick at 30 Hz
    teleop.connect()
    assert opened[0][0]["axis_convention"] == "ros"
    q_prev = np.array(teleop.config.start_joints)
    for i in range(21):
        action = teleop.get_action()
        assert set(action) == set(JOINT_KEYS) | {GRIPPER_KEY}
        q = np.array([action[k] for k in JOINT_KEYS])
        assert np.linalg.norm(q - q_prev) <= 0.02 + 1e-9
        assert np.all(q >= FR3_JOINT_LOWER) and np.all(q <= FR3_JOINT_UPPER)
        assert action[GRIPPER_KEY] == (0.0 if i < 20 else 0.08)  # button 0 closes, button 1 opens
        q_prev = q
    assert np.linalg.norm(q_prev - np.array(teleop.config.start_joints)) > 0.1
    with pytest.raises(ValueError, match="max_joint_speed"):
        make("fr3_spacemouse", max_joint_speed=3.0)  # 0.1 rad per tick would reach the guard threshold
    teleop.disconnect()
    assert opened[0][1].closed and not teleop.is_connected


def test_deadzone_holds_still(fake_pyspacemouse):
    module, _ = fake_pyspacemouse
    module.script = [sm_state(x=0.03, roll=-0.04)]
    teleop = make("fr3_spacemouse")
    teleop.connect()
    action = teleop.get_action()
    np.testing.assert_array_equal([action[k] for k in JOINT_KEYS], teleop.config.start_joints)


def test_keyboard_without_pynput_fails_clearly(monkeypatch):
    def no_pynput(config):
        raise ImportError("'pynput' is not installed")

    monkeypatch.setattr(fr3_teleop, "make_lerobot_keyboard", no_pynput)
    with pytest.raises(ImportError, match="pynput"):
        make("fr3_keyboard").connect()


def test_keyboard_headless_refuses(monkeypatch):
    """LeRobot's KeyboardTeleop leaves its listener unset where pynput cannot capture keys."""
    fake = types.SimpleNamespace(connect=lambda: None, is_connected=False)
    monkeypatch.setattr(fr3_teleop, "make_lerobot_keyboard", lambda config: fake)
    with pytest.raises(ConnectionError, match="headless"):
        make("fr3_keyboard").connect()


def test_keyboard_keys_map_to_motion(monkeypatch):
    pressed = {"w": None, "c": None}
    fake = types.SimpleNamespace(connect=lambda: None, is_connected=True, get_action=lambda: dict(pressed),
                                 disconnect=lambda: None)
    monkeypatch.setattr(fr3_teleop, "make_lerobot_keyboard", lambda config: fake)
    teleop = make("fr3_keyboard")
    teleop.connect()
    p0 = teleop.ik.tcp_position(teleop.q)
    for _ in range(15):
        action = teleop.get_action()
    assert teleop.ik.tcp_position(teleop.q)[0] - p0[0] > 0.03  # "w" = +x
    assert action[GRIPPER_KEY] == 0.0  # "c" = close
    teleop.disconnect()


def test_teleop_drives_sim_fr3_within_guard(fake_pyspacemouse):
    """Closed loop at 30 Hz: every teleop target passes the guard and the arm follows it."""
    module, _ = fake_pyspacemouse
    module.script = [sm_state(x=0.6, y=-0.4, z=0.5, pitch=0.5)] * 60
    robot = FR3(FR3Config(backend="sim", id="teleop_sim", control_hz=30, sim_cameras=[]))
    teleop = make("fr3_spacemouse", fps=30)
    robot.connect()
    teleop.connect()
    try:
        worst = 0.0
        for _ in range(60):
            action = teleop.get_action()
            target = np.array([action[k] for k in JOINT_KEYS])
            worst = max(worst, float(np.linalg.norm(target - robot.read_joint_positions())))
            robot.send_action(action)
        assert not robot.episode_failed and robot.guard.n_accepted == 60
        assert worst < 0.06  # comfortably inside the 0.1 rad threshold
        assert np.linalg.norm(robot.read_joint_positions() - teleop.q) < 0.05
        assert np.linalg.norm(teleop.q - np.array(robot.config.home_joints)) > 0.2
    finally:
        teleop.disconnect()
        robot.disconnect()


def test_send_feedback_reanchors_target(fake_pyspacemouse):
    teleop = make("fr3_spacemouse")
    teleop.connect()
    joints = np.array(teleop.config.start_joints) + 0.1
    teleop.send_feedback({**dict(zip(JOINT_KEYS, joints, strict=True)), GRIPPER_KEY: 0.02})
    action = teleop.get_action()
    np.testing.assert_allclose([action[k] for k in JOINT_KEYS], joints)
    assert action[GRIPPER_KEY] == 0.02
