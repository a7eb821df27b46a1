"""FR3 teleoperators: a 6D input device -> end-effector twist -> differential IK -> FR3 joint targets.

``get_action()`` returns the same 8 keys as the FR3 robot's action (``joint_1.pos`` .. ``joint_7.pos`` in rad,
``gripper.pos`` width in m), so ``lerobot-record`` stores the joint position target as the action, as in
the paper. The IK uses the kinematics of the MuJoCo Franka model of the sim backend
(``lerobot_fdp.robots.fr3.sim_model``; Panda and FR3 share their DH parameters): one damped
least-squares step per call, ``dq = J^T (J J^T + lambda^2 I)^-1 v dt``, capped at ``max_joint_step`` and
kept ``joint_limit_margin`` inside the FR3 joint limits.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator

from lerobot_fdp.robots.fr3.fr3 import GRIPPER_KEY, JOINT_KEYS
from lerobot_fdp.robots.safety import FR3_JOINT_LOWER, FR3_JOINT_UPPER
from lerobot_fdp.teleoperators.config_fr3_teleop import (
    FR3EETeleopConfig,
    FR3KeyboardConfig,
    FR3SpaceMouseConfig,
)

logger = logging.getLogger(__name__)

TELEOP_EXTRA_HINT = "pip install lerobot_policy_fdp[teleop]"
TCP_OFFSET = np.array([0.0, 0.0, 0.21])  # tool centre point in the link-7 frame [m] (flange + hand)


def import_pyspacemouse():
    """Import pyspacemouse (an optional extra) or fail with the install hint."""
    try:
        import pyspacemouse
    except (ImportError, OSError) as e:  # OSError: easyhid could not load the hidapi shared library
        raise ImportError(
            f"--teleop.type=fr3_spacemouse needs pyspacemouse: `{TELEOP_EXTRA_HINT}` "
            f"(and the system hidapi library, e.g. `apt install libhidapi-dev`). Cause: {e}"
        ) from e
    return pyspacemouse


class JointTargetIK:
    """Damped least-squares differential IK on the MuJoCo Franka model, in FR3 joint coordinates."""

    def __init__(self, damping: float = 0.05, max_joint_step: float = 0.03, limit_margin: float = 0.05):
        import mujoco

        from lerobot_fdp.robots.fr3.sim_model import SIM_JOINT_OFFSET, build_model

        self._mj = mujoco
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self._offset = SIM_JOINT_OFFSET
        self._body = self.model.body("panda0_link7").id
        self.damping = damping
        self.max_joint_step = max_joint_step
        self.lower = FR3_JOINT_LOWER + limit_margin
        self.upper = FR3_JOINT_UPPER - limit_margin

    def _forward(self, q: np.ndarray) -> None:
        self.data.qpos[:7] = q + self._offset
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_comPos(self.model, self.data)  # cdof, needed by mj_jac

    def tcp_position(self, q: np.ndarray) -> np.ndarray:
        """TCP position in the robot base frame [m] for FR3 joints ``q`` (7,)."""
        self._forward(np.asarray(q, dtype=float))
        return self.data.xpos[self._body] + self.data.xmat[self._body].reshape(3, 3) @ TCP_OFFSET

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 7) geometric Jacobian of the TCP (linear; angular) in the base frame."""
        point = self.tcp_position(q)
        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        self._mj.mj_jac(self.model, self.data, jacp, jacr, point, self._body)
        return np.vstack([jacp[:, :7], jacr[:, :7]])

    def step(self, q: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
        """Joint target after moving the TCP by ``twist`` (6,: v [m/s], omega [rad/s], base frame) for ``dt``."""
        q = np.asarray(q, dtype=float)
        twist = np.asarray(twist, dtype=float)
        if not np.any(twist):
            return q.copy()
        jac = self.jacobian(q)
        dq = jac.T @ np.linalg.solve(jac @ jac.T + self.damping**2 * np.eye(6), twist * dt)
        norm = float(np.linalg.norm(dq))
        if norm > self.max_joint_step:
            dq *= self.max_joint_step / norm
        return np.clip(q + dq, self.lower, self.upper)


class FR3EETeleop(Teleoperator):
    """Base class: subclasses implement ``_open_device``, ``_read_device`` -> (twist in [-1, 1]^6, gripper)
    where gripper is "open", "close" or None (keep), and ``_close_device``."""

    config_class = FR3EETeleopConfig
    name = "fr3_ee"

    def __init__(self, config: FR3EETeleopConfig):
        super().__init__(config)
        self.config = config
        self.ik: JointTargetIK | None = None
        self.q = np.asarray(config.start_joints, dtype=float)
        self.gripper = config.gripper_open
        self._connected = False

    @property
    def action_features(self) -> dict:
        return {**dict.fromkeys(JOINT_KEYS, float), GRIPPER_KEY: float}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise RuntimeError(f"{self} is already connected")
        self._open_device()
        self.ik = JointTargetIK(self.config.ik_damping, self.config.max_joint_step, self.config.joint_limit_margin)
        self.reset(self.config.start_joints)
        self._connected = True
        logger.info("%s connected; joint target starts at %s", self, np.round(self.q, 4).tolist())

    def reset(self, joints, gripper_width: float | None = None) -> None:
        """Re-anchor the integrated joint target (e.g. to the robot's measured joints)."""
        self.q = np.asarray(joints, dtype=float).reshape(7).copy()
        if gripper_width is not None:
            self.gripper = float(gripper_width)

    def twist_from_input(self, axes: np.ndarray) -> np.ndarray:
        axes = np.clip(np.asarray(axes, dtype=float).reshape(6), -1.0, 1.0)
        return np.r_[axes[:3] * self.config.max_linear_speed, axes[3:] * self.config.max_angular_speed]

    def get_action(self) -> dict[str, Any]:
        if not self._connected:
            raise ConnectionError(f"{self} is not connected")
        axes, gripper = self._read_device()
        self.q = self.ik.step(self.q, self.twist_from_input(axes), 1.0 / self.config.fps)
        if gripper == "open":
            self.gripper = self.config.gripper_open
        elif gripper == "close":
            self.gripper = self.config.gripper_closed
        return {**{k: float(v) for k, v in zip(JOINT_KEYS, self.q, strict=True)}, GRIPPER_KEY: float(self.gripper)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """Joint feedback (``joint_*.pos``) re-anchors the target to the robot; anything else is ignored."""
        if all(k in feedback for k in JOINT_KEYS):
            self.reset([feedback[k] for k in JOINT_KEYS], feedback.get(GRIPPER_KEY))

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            self._close_device()
        finally:
            self._connected = False
            self.ik = None

    def _open_device(self) -> None:
        raise NotImplementedError

    def _read_device(self) -> tuple[np.ndarray, str | None]:
        raise NotImplementedError

    def _close_device(self) -> None:
        pass


class FR3SpaceMouse(FR3EETeleop):
    """``--teleop.type=fr3_spacemouse``: 6D SpaceMouse twist (pyspacemouse) -> FR3 joint targets."""

    config_class = FR3SpaceMouseConfig
    name = "fr3_spacemouse"

    def __init__(self, config: FR3SpaceMouseConfig):
        super().__init__(config)
        self._device = None

    def _open_device(self) -> None:
        psm = import_pyspacemouse()
        convention = getattr(psm, "AxisConvention", None)
        convention = getattr(convention, self.config.axis_convention.upper(), None) if convention else None
        self._device = psm.open(device=self.config.device, device_index=self.config.device_index,
                                axis_convention=convention)
        if not self._device:
            raise ConnectionError("pyspacemouse found no SpaceMouse (check the USB connection and hidraw permissions)")

    def _read_device(self) -> tuple[np.ndarray, str | None]:
        state = self._device.read()
        axes = np.array([state.x, state.y, state.z, state.roll, state.pitch, state.yaw], dtype=float)
        axes[np.abs(axes) < self.config.deadzone] = 0.0
        buttons = list(getattr(state, "buttons", []) or [])
        gripper = "close" if buttons[:1] == [1] else "open" if buttons[1:2] == [1] else None
        return axes, gripper

    def _close_device(self) -> None:
        if self._device is not None:
            self._device.close()
            self._device = None


# Held-key map for the keyboard fallback. Avoids the keys lerobot-record uses for its own controls
# (arrows, n, r, q, esc): w/s = +x/-x, a/d = +y/-y, t/g = +z/-z, j/l = +yaw/-yaw, c = close, v = open.
KEY_AXES = {"w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "t": (2, 1.0), "g": (2, -1.0),
            "j": (5, 1.0), "l": (5, -1.0)}
KEY_CLOSE, KEY_OPEN = "c", "v"


def make_lerobot_keyboard(config: FR3KeyboardConfig):
    """LeRobot's own held-key keyboard teleoperator (pynput), used as the key source."""
    from lerobot.teleoperators.keyboard import KeyboardTeleop, KeyboardTeleopConfig

    return KeyboardTeleop(KeyboardTeleopConfig(id=config.id, calibration_dir=config.calibration_dir))


class FR3Keyboard(FR3EETeleop):
    """``--teleop.type=fr3_keyboard``: held keys (through LeRobot's ``KeyboardTeleop``) -> FR3 joint targets."""

    config_class = FR3KeyboardConfig
    name = "fr3_keyboard"

    def __init__(self, config: FR3KeyboardConfig):
        super().__init__(config)
        self._keyboard = None

    def _open_device(self) -> None:
        try:
            self._keyboard = make_lerobot_keyboard(self.config)
        except ImportError as e:
            raise ImportError(f"--teleop.type=fr3_keyboard needs pynput (`pip install pynput`): {e}") from e
        self._keyboard.connect()
        if not self._keyboard.is_connected:
            raise ConnectionError(
                "pynput cannot capture the keyboard here (needs an X11 session, macOS with input monitoring, or "
                "Windows; not Wayland or a headless/SSH shell). Use --teleop.type=fr3_spacemouse instead."
            )

    def _read_device(self) -> tuple[np.ndarray, str | None]:
        pressed = set(self._keyboard.get_action())
        axes = np.zeros(6)
        for key, (axis, sign) in KEY_AXES.items():
            if key in pressed:
                axes[axis] += sign
        gripper = "close" if KEY_CLOSE in pressed else "open" if KEY_OPEN in pressed else None
        return axes, gripper

    def _close_device(self) -> None:
        if self._keyboard is not None and self._keyboard.is_connected:
            self._keyboard.disconnect()
        self._keyboard = None
