"""Configs of the FR3 teleoperators (importing this module imports no device library and no mujoco)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig

from lerobot_fdp.robots.fr3.config_fr3 import FR3_HOME


@dataclass(kw_only=True)
class FR3EETeleopConfig(TeleoperatorConfig):
    """Shared by the FR3 teleoperators: end-effector twist -> damped least-squares IK -> joint targets.

    The teleoperator integrates its own joint target ``q`` from ``start_joints`` (LeRobot's record loop gives
    teleoperators no robot state), so the robot must start at ``start_joints``: the sim backend homes to
    ``--robot.home_joints`` on connect; on the real arm use ``--robot.home_on_connect=true``. If the
    robot cannot follow (contact, a different start pose) the target runs away from the measured joints and
    the robot's safety guard stops it.
    """

    fps: float = 30.0  # rate at which get_action() is called (= --dataset.fps); one IK step per call
    start_joints: tuple[float, ...] = FR3_HOME
    max_linear_speed: float = 0.08  # m/s at full deflection
    max_angular_speed: float = 0.40  # rad/s at full deflection
    # Cap on ||dq/dt||_2 [rad/s]. The guard sees ||target - measured|| = speed * (1/fps + tracking lag):
    # the sim's joint controller lags ~0.1 s, so 0.3 rad/s gives ~0.04 rad at 30 Hz and ~0.06 rad between
    # the 10 Hz training frames (threshold 0.1).
    max_joint_speed: float = 0.3
    ik_damping: float = 0.05  # damped least squares lambda
    joint_limit_margin: float = 0.05  # rad inside the FR3 joint limits
    gripper_open: float = 0.08  # m
    gripper_closed: float = 0.0  # m

    def __post_init__(self):
        if len(self.start_joints) != 7:
            raise ValueError("start_joints needs 7 values")
        if not 0 < self.max_joint_speed / self.fps < 0.1:
            raise ValueError("max_joint_speed / fps must be in (0, 0.1) rad per tick (below the FR3 safety threshold)")

    @property
    def max_joint_step(self) -> float:
        """Cap on ||q_next - q||_2 per get_action() call [rad]."""
        return self.max_joint_speed / self.fps


@TeleoperatorConfig.register_subclass("fr3_spacemouse")
@dataclass(kw_only=True)
class FR3SpaceMouseConfig(FR3EETeleopConfig):
    """3Dconnexion SpaceMouse through pyspacemouse (``pip install lerobot_policy_fdp[teleop]``).

    Axes in pyspacemouse's ``ros`` convention (x forward, y left, z up, as the FR3 base frame when the
    operator stands behind the robot). Button 0 closes the gripper, button 1 opens it.
    """

    device: str | None = None  # pyspacemouse device name; None = first SpaceMouse found
    device_index: int = 0
    axis_convention: str = "ros"
    deadzone: float = 0.05  # |axis| below this is treated as 0


@TeleoperatorConfig.register_subclass("fr3_keyboard")
@dataclass(kw_only=True)
class FR3KeyboardConfig(FR3EETeleopConfig):
    """Keyboard fallback through LeRobot's ``keyboard_ee`` teleoperator (pynput; needs an X11 session,
    macOS with input monitoring, or Windows: not Wayland or headless). Arrows: x/y; left/right shift: z
    down/up; right/left ctrl: open/close the gripper. Translation only."""
