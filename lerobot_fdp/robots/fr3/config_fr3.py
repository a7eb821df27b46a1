"""``--robot.type=fr3`` config (importing this module is cheap: no Franka library, no mujoco)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

FR3_HOME = (0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854)


@RobotConfig.register_subclass("fr3")
@dataclass
class FR3Config(RobotConfig):
    """Franka Research 3, joint position control, with the joint-delta safety stop.

    backend: "real" (franky-control, needs ``pip install lerobot_policy_fdp[fr3]``) or "sim" (MuJoCo).
    control_hz: rate at which ``send_action`` is called (10 for policy rollout, 30 for recording); the
        sim backend integrates 1/control_hz seconds per command.
    """

    backend: str = "real"
    robot_ip: str = "172.16.0.2"
    # Real backend, DEVELOPMENT ONLY: connect although the kernel has no realtime capabilities (franky
    # RealtimeConfig.Ignore), e.g. to the franka-sim protocol simulator on 127.0.0.1. Never on the real arm:
    # libfranka's 1 kHz loop then misses deadlines and the robot aborts motions (communication_constraints).
    ignore_realtime: bool = False
    # Real backend: on disconnect, wait at most this long for the last accepted target to be reached.
    finish_motion_timeout_s: float = 2.0
    control_hz: float = 10.0
    # Safety stop: ||j_target - j_current||_2 <= safety_threshold [rad]; can't be disabled on "real".
    safety_threshold: float = 0.1
    # Real backend: fraction of FR3 velocity/acceleration/jerk limits used by the joint controller.
    relative_dynamics_factor: float = 0.2
    gripper_speed: float = 0.05  # m/s
    gripper_min_change: float = 0.005  # m; smaller gripper width changes are not sent
    home_joints: tuple[float, ...] = FR3_HOME
    # Real backend: move (blocking, franky JointMotion) to home_joints in connect(), e.g. before recording
    # with an fr3_* teleoperator, whose joint target starts at home. The sim backend always starts at home.
    home_on_connect: bool = False
    # Real backend cameras (LeRobot camera configs: opencv / intelrealsense).
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    # Sim backend cameras: names from ("wrist", "static"), rendered at sim_image_height x sim_image_width.
    sim_cameras: list[str] = field(default_factory=lambda: ["wrist", "static"])
    sim_image_height: int = 96
    sim_image_width: int = 128
    # Sim backend, rehearsal of a camera failure: from this observation of each episode on, every sim
    # camera delivers nothing (the robot then passes blank frames on, as it does for a real camera that
    # stops: see FR3.get_observation). None: the cameras never fail.
    sim_camera_failure_step: int | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.backend not in ("real", "sim"):
            raise ValueError(f"robot.backend must be 'real' or 'sim', got {self.backend!r}")
        if self.sim_camera_failure_step is not None and self.sim_camera_failure_step < 0:
            raise ValueError(f"robot.sim_camera_failure_step must be >= 0, got {self.sim_camera_failure_step}")
        if len(self.home_joints) != 7:
            raise ValueError("home_joints needs 7 values")
