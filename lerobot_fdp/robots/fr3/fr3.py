"""LeRobot ``Robot`` for the Franka Research 3 (``--robot.type=fr3``), real or MuJoCo backend.

Observation: ``joint_1.pos`` .. ``joint_7.pos`` [rad], ``gripper.pos`` (width, m), one (H, W, 3) uint8
image per camera. Action: same 8 scalars; the arm targets pass the JointDeltaGuard before anything is sent.
"""

from __future__ import annotations

import logging
from functools import cached_property
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot

from lerobot_fdp.robots.fr3.config_fr3 import FR3Config
from lerobot_fdp.robots.safety import JointDeltaGuard, RobotFaultError, sigint_deferred

logger = logging.getLogger(__name__)

JOINT_KEYS = [f"joint_{i}.pos" for i in range(1, 8)]
GRIPPER_KEY = "gripper.pos"


class FR3(Robot):
    config_class = FR3Config
    name = "fr3"

    def __init__(self, config: FR3Config):
        super().__init__(config)
        self.config = config
        self.backend = self._make_backend(config)
        self.guard = JointDeltaGuard(threshold=config.safety_threshold, on_stop=self.backend.stop)
        self.n_sent = 0  # commands handed to the backend this episode (accepted by the guard and sent)
        self._failed_cameras: set[str] = set()  # cameras whose failure was logged this episode
        self.cameras = {}
        if config.backend == "real" and config.cameras:
            from lerobot.cameras import make_cameras_from_configs

            self.cameras = make_cameras_from_configs(config.cameras)

    @staticmethod
    def _make_backend(config: FR3Config):
        if config.backend == "sim":
            from lerobot_fdp.robots.fr3.backend_sim import SimFR3Backend

            return SimFR3Backend(config.control_hz, np.asarray(config.home_joints), config.sim_cameras,
                                 config.sim_image_height, config.sim_image_width, config.sim_camera_failure_step)
        from lerobot_fdp.robots.fr3.backend_real import RealFR3Backend, import_franky

        import_franky()  # fail at construction, with the install hint, not mid-rollout
        return RealFR3Backend(config.robot_ip, config.relative_dynamics_factor, config.gripper_speed,
                              config.gripper_min_change, ignore_realtime=config.ignore_realtime)

    @property
    def _camera_shapes(self) -> dict[str, tuple[int, int, int]]:
        if self.config.backend == "sim":
            h, w = self.config.sim_image_height, self.config.sim_image_width
            return {name: (h, w, 3) for name in self.config.sim_cameras}
        return {name: (cfg.height, cfg.width, 3) for name, cfg in self.config.cameras.items()}

    @cached_property
    def observation_features(self) -> dict:
        return {**dict.fromkeys(JOINT_KEYS, float), GRIPPER_KEY: float, **self._camera_shapes}

    @cached_property
    def action_features(self) -> dict:
        return {**dict.fromkeys(JOINT_KEYS, float), GRIPPER_KEY: float}

    @property
    def is_connected(self) -> bool:
        return self.backend.connected and all(cam.is_connected for cam in self.cameras.values())

    def connect(self, calibrate: bool = True) -> None:
        self.backend.connect()
        if self.config.home_on_connect and self.config.backend == "real":
            self.backend.reset(np.asarray(self.config.home_joints, dtype=float))
        for cam in self.cameras.values():
            cam.connect()
        self.guard.reset()
        self.n_sent = 0
        self._failed_cameras.clear()
        logger.info("%s connected (backend=%s)", self, self.config.backend)

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass  # the FR3 is factory calibrated

    def configure(self) -> None:
        pass

    def read_joint_positions(self) -> np.ndarray:
        """Current arm joints, (7,) rad. Raises RobotFaultError (episode failed) on a robot fault."""
        try:
            return self.backend.read_joints()
        except RobotFaultError as e:
            self._robot_fault(e)
            raise

    def _robot_fault(self, error: RobotFaultError) -> RobotFaultError:
        """A fault of the robot itself (connection lost, reflex): episode failed, nothing more is sent."""
        if not self.guard.tripped:
            logger.error("ROBOT FAULT: %s; episode marked failed, no further command is sent until "
                         "reset_episode()", error)
            self.guard.fail(f"robot fault: {error}")
            self.backend.stop()
        return error

    def get_observation(self) -> dict[str, Any]:
        """Joints, gripper width, camera images. Raises RobotFaultError (episode failed) on a robot fault."""
        if not self.is_connected:
            raise ConnectionError(f"{self} is not connected")
        try:
            q = self.backend.read_joints()
            gripper_width = self.backend.read_gripper()
        except RobotFaultError as e:
            self._robot_fault(e)
            raise
        obs: dict[str, Any] = {k: float(v) for k, v in zip(JOINT_KEYS, q, strict=True)}
        obs[GRIPPER_KEY] = gripper_width
        shapes = self._camera_shapes
        try:
            obs.update(self.backend.read_images())
        except (RuntimeError, TimeoutError, OSError) as e:
            obs.update({name: self._blank_frame(name, shapes[name], e) for name in self.config.sim_cameras})
        for name, cam in self.cameras.items():
            try:
                obs[name] = cam.read_latest()
            except (RuntimeError, TimeoutError, OSError, ConnectionError) as e:  # NotConnectedError is one
                obs[name] = self._blank_frame(name, shapes[name], e)
        return obs

    def _blank_frame(self, name: str, shape: tuple[int, int, int], error: Exception) -> np.ndarray:
        """What a camera that delivered nothing contributes: a black frame, logged once per episode. An FDP
        policy with the camera de-prioritised then acts on its base (--policy.on_deprioritized_failure);
        the joint-delta guard checks every command as always."""
        if name not in self._failed_cameras:
            self._failed_cameras.add(name)
            logger.warning("CAMERA FAILURE: '%s' delivered no frame (%s: %s); passing black frames on until it "
                           "recovers", name, type(error).__name__, error)
        return np.zeros(shape, dtype=np.uint8)

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Guard-check the 7 joint targets against the measured joints, then command them.

        Raises SafetyStopError (nothing sent, robot stopped, episode failed) on a violation, RobotFaultError
        (episode failed, nothing more sent) when the robot itself fails: connection lost, a reflex.
        """
        if not self.is_connected:
            raise ConnectionError(f"{self} is not connected")
        target = np.array([float(action.get(k, np.nan)) for k in JOINT_KEYS])
        gripper = action.get(GRIPPER_KEY)
        gripper = None if gripper is None or not np.isfinite(float(gripper)) else float(gripper)
        with sigint_deferred():  # checked, sent and counted whole: the guard's count is the commands sent
            try:
                current = self.backend.read_joints()
            except RobotFaultError as e:
                self._robot_fault(e)
                raise
            target = self.guard.check(target, current)
            try:
                self.backend.command(target, gripper)
            except RobotFaultError as e:
                self._robot_fault(e)
                raise
            self.n_sent += 1
        sent = {k: float(v) for k, v in zip(JOINT_KEYS, target, strict=True)}
        if gripper is not None:
            sent[GRIPPER_KEY] = gripper
        return sent

    @property
    def episode_failed(self) -> bool:
        return self.guard.episode_failed

    def reset_episode(self, joints: np.ndarray | None = None) -> None:
        """Home the arm (default ``config.home_joints``) and re-arm the safety guard."""
        self.backend.reset(np.asarray(self.config.home_joints if joints is None else joints, dtype=float))
        self.guard.reset()
        self.n_sent = 0
        self._failed_cameras.clear()

    def disconnect(self) -> None:
        if self.config.backend == "real" and self.backend.connected and not self.guard.tripped:
            try:  # let the last accepted target finish (<= safety_threshold away) instead of cutting it short
                self.backend.finish_motion(self.config.finish_motion_timeout_s)
            except RobotFaultError as e:
                self._robot_fault(e)
        logger.info("%s safety guard summary: %d commands accepted, episode_failed=%s%s", self,
                    self.guard.n_accepted, self.guard.episode_failed,
                    f" ({self.guard.failure_reason})" if self.guard.failure_reason else "")
        logger.info("%s commands sent to the %s backend: %d", self, self.config.backend, self.n_sent)
        for cam in self.cameras.values():
            if cam.is_connected:
                cam.disconnect()
        if self.backend.connected:
            self.backend.disconnect()
        logger.info("%s disconnected", self)
