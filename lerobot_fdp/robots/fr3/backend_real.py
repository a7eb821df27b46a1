"""Real FR3 backend through franky-control (libfranka + Ruckig; 1 kHz loop runs in C++)."""

from __future__ import annotations

import numpy as np

FR3_EXTRA_HINT = "pip install lerobot_policy_fdp[fr3]"


def import_franky():
    try:
        import franky
    except ImportError as e:
        raise ImportError(
            f"The real FR3 backend needs the Franka client library franky-control: `{FR3_EXTRA_HINT}` "
            "(or use --robot.backend=sim)."
        ) from e
    return franky


class RealFR3Backend:
    """Each ``command`` starts an asynchronous JointMotion that preempts the previous one."""

    def __init__(self, robot_ip: str, relative_dynamics_factor: float, gripper_speed: float,
                 gripper_min_change: float):
        self.robot_ip = robot_ip
        self.relative_dynamics_factor = relative_dynamics_factor
        self.gripper_speed = gripper_speed
        self.gripper_min_change = gripper_min_change
        self.robot = None
        self.gripper = None
        self._last_gripper_cmd: float | None = None
        self.connected = False

    def connect(self) -> None:
        franky = import_franky()
        self._franky = franky
        self.robot = franky.Robot(self.robot_ip)
        self.robot.recover_from_errors()
        self.robot.relative_dynamics_factor = self.relative_dynamics_factor
        self.gripper = franky.Gripper(self.robot_ip)
        self.connected = True

    def reset(self, joints: np.ndarray, gripper_width: float | None = None) -> None:
        """Move (blocking) to ``joints``; used for homing between episodes."""
        self.robot.recover_from_errors()
        self.robot.move(self._franky.JointMotion(list(map(float, joints))))

    def read_joints(self) -> np.ndarray:
        return np.asarray(self.robot.current_joint_positions, dtype=float).reshape(7)

    def read_gripper(self) -> float:
        return float(self.gripper.width)

    def command(self, joints: np.ndarray, gripper_width: float | None) -> None:
        motion = self._franky.JointMotion(list(map(float, joints)))
        self.robot.move(motion, asynchronous=True)
        if gripper_width is not None and (
            self._last_gripper_cmd is None or abs(gripper_width - self._last_gripper_cmd) > self.gripper_min_change
        ):
            self.gripper.move_async(float(gripper_width), self.gripper_speed)
            self._last_gripper_cmd = float(gripper_width)

    def stop(self) -> None:
        self.robot.stop()

    def read_images(self) -> dict[str, np.ndarray]:
        return {}  # real cameras are LeRobot cameras owned by the FR3 robot

    def disconnect(self) -> None:
        if self.robot is not None:
            try:
                self.robot.stop()
            finally:
                self.robot = None
                self.gripper = None
        self.connected = False
