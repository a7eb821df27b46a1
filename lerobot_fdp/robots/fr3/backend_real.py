"""Real FR3 backend through franky-control (libfranka + Ruckig; 1 kHz loop runs in C++).

Faults: every call into franky first collects the outcome of the running asynchronous motion
(``poll_motion``, non-blocking), so a fault that happened in libfranka's control thread (the connection lost,
a reflex that aborted the motion) surfaces on the next read or command as ``RobotFaultError`` naming it. After
a fault the backend sends nothing more (franky's own behaviour on a dead connection is inconsistent: a later
``move`` can return without error); ``reset()`` recovers (franky's error recovery, or a reconnect when the
connection was lost) where the robot allows it.
"""

from __future__ import annotations

import logging

import numpy as np

from lerobot_fdp.robots.safety import RobotFaultError

logger = logging.getLogger(__name__)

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


def describe_fault(error: BaseException) -> tuple[str, bool]:
    """(message naming what happened, whether the connection to the robot is lost)."""
    name, text = type(error).__name__, str(error).strip()
    if name == "NetworkException" or text == "Net Exception":
        return f"lost the connection to the robot ({name}: {text})", True
    if name == "ControlException" and "reflex" in text:
        return f"the robot aborted the motion by a reflex ({name}: {text})", False
    if name in ("ControlException", "CommandException"):
        return f"the robot rejected the command ({name}: {text})", False
    return f"the robot client failed ({name}: {text})", False


class RealFR3Backend:
    """Each ``command`` starts an asynchronous JointMotion that preempts the previous one."""

    def __init__(self, robot_ip: str, relative_dynamics_factor: float, gripper_speed: float,
                 gripper_min_change: float, ignore_realtime: bool = False):
        self.robot_ip = robot_ip
        self.relative_dynamics_factor = relative_dynamics_factor
        self.gripper_speed = gripper_speed
        self.gripper_min_change = gripper_min_change
        self.ignore_realtime = ignore_realtime
        self.robot = None
        self.gripper = None
        self._last_gripper_cmd: float | None = None
        self.connected = False
        self.fault: str | None = None  # set on the first fault; nothing is sent while it is set
        self.connection_lost = False

    def connect(self) -> None:
        franky = import_franky()
        self._franky = franky
        realtime = franky.RealtimeConfig.Ignore if self.ignore_realtime else franky.RealtimeConfig.Enforce
        if self.ignore_realtime:
            logger.warning("FR3 at %s: realtime_config=Ignore (--robot.ignore_realtime=true): development only, "
                           "e.g. a simulated robot on loopback; never on the real arm", self.robot_ip)
        try:
            self.robot = franky.Robot(self.robot_ip, realtime_config=realtime)
            self.robot.recover_from_errors()
            self.robot.relative_dynamics_factor = self.relative_dynamics_factor
            self.gripper = franky.Gripper(self.robot_ip)
        except Exception as e:
            self.robot = self.gripper = None
            hint = (" (developing against a simulated robot, e.g. franka-sim on 127.0.0.1? "
                    "--robot.ignore_realtime=true; never on the real arm)"
                    if type(e).__name__ == "RealtimeException" else "")
            raise ConnectionError(
                f"could not connect to the FR3 at {self.robot_ip}: {type(e).__name__}: {e}{hint}") from e
        self.fault, self.connection_lost, self._last_gripper_cmd = None, False, None
        self.connected = True

    def _raise_fault(self, error: BaseException) -> None:
        message, lost = describe_fault(error)
        if self.fault is None:
            self.fault = message
            self.connection_lost = lost
        raise RobotFaultError(self.fault) from error

    def _check(self) -> None:
        """Raise RobotFaultError if a fault is latched or the running motion failed (non-blocking)."""
        if self.fault is not None:
            raise RobotFaultError(self.fault)
        try:
            self.robot.poll_motion()
        except Exception as e:
            self._raise_fault(e)

    def _call(self, fn, *args):
        self._check()
        try:
            return fn(*args)
        except Exception as e:
            try:  # the motion's own error names the cause better than the read that ran into it
                self.robot.poll_motion()
            except Exception as motion_error:
                self._raise_fault(motion_error)
            self._raise_fault(e)

    def reset(self, joints: np.ndarray, gripper_width: float | None = None) -> None:
        """Recover from errors (reconnect if the connection was lost), then move (blocking) to ``joints``."""
        if self.connection_lost:
            logger.info("FR3: reconnecting to %s after: %s", self.robot_ip, self.fault)
            self.robot = self.gripper = None
            self.connect()
        self.fault = None
        self._call(self.robot.recover_from_errors)
        self._call(self.robot.move, self._franky.JointMotion(list(map(float, joints))))

    def read_joints(self) -> np.ndarray:
        return np.asarray(self._call(lambda: self.robot.current_joint_positions), dtype=float).reshape(7)

    def read_gripper(self) -> float:
        return float(self._call(lambda: self.gripper.width))

    def command(self, joints: np.ndarray, gripper_width: float | None) -> None:
        motion = self._franky.JointMotion(list(map(float, joints)))
        self._call(lambda: self.robot.move(motion, asynchronous=True))
        if gripper_width is not None and (
            self._last_gripper_cmd is None or abs(gripper_width - self._last_gripper_cmd) > self.gripper_min_change
        ):
            self._call(self.gripper.move_async, float(gripper_width), self.gripper_speed)
            self._last_gripper_cmd = float(gripper_width)

    def finish_motion(self, timeout_s: float) -> None:
        """Let the last (guard-checked) target finish, at most ``timeout_s``; a fault raises RobotFaultError."""
        self._call(self.robot.join_motion, float(timeout_s))

    def stop(self) -> None:
        if self.robot is None or self.connection_lost:
            return  # nothing can reach a robot whose connection is gone
        try:
            self.robot.stop()
        except Exception as e:  # e.g. the connection went away just now
            logger.warning("FR3: stop failed: %s: %s", type(e).__name__, e)

    def read_images(self) -> dict[str, np.ndarray]:
        return {}  # real cameras are LeRobot cameras owned by the FR3 robot

    def disconnect(self) -> None:
        try:
            self.stop()
        finally:
            self.robot = None
            self.gripper = None
            self.connected = False
