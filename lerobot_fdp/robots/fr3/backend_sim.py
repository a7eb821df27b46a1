"""MuJoCo FR3 backend: a joint position controller that reaches each target in 1/control_hz seconds."""

from __future__ import annotations

import numpy as np

from lerobot_fdp.robots.fr3.sim_model import SIM_JOINT_OFFSET, build_model

FINGER_MAX = 0.04  # m per finger; gripper width = 2 * finger


class SimFR3Backend:
    """Joint state/commands in FR3 coordinates (7,), gripper width in m, images (H, W, 3) uint8."""

    def __init__(self, control_hz: float, home: np.ndarray, cameras: list[str], height: int, width: int,
                 camera_failure_step: int | None = None):
        from lerobot_fdp.envs.mujoco_gl import choose_mujoco_gl

        choose_mujoco_gl()  # its cameras render offscreen: EGL on a headless Linux host, before mujoco is imported
        import mujoco

        self._mj = mujoco
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self.n_substeps = max(1, round(1.0 / (control_hz * self.model.opt.timestep)))
        self.home = np.asarray(home, dtype=float)
        self.camera_names = list(cameras)
        self.height, self.width = height, width
        self._renderer = None
        self.camera_failure_step = camera_failure_step
        self._image_reads = 0  # read_images calls since the last reset
        self.connected = False
        self.stopped = False

    def connect(self) -> None:
        if self.camera_names:
            self._renderer = self._mj.Renderer(self.model, self.height, self.width)
            for flag in (self._mj.mjtRndFlag.mjRND_SHADOW, self._mj.mjtRndFlag.mjRND_REFLECTION):
                self._renderer.scene.flags[flag] = False
        self.reset(self.home)
        self.connected = True

    def reset(self, joints: np.ndarray, gripper_width: float = 2 * FINGER_MAX) -> None:
        """Teleport to ``joints`` (7,) and hold there."""
        self._mj.mj_resetData(self.model, self.data)
        q = np.asarray(joints, dtype=float) + SIM_JOINT_OFFSET
        finger = np.clip(gripper_width / 2, 0.0, FINGER_MAX)
        self.data.qpos[:7], self.data.qpos[7:9] = q, finger
        self.data.ctrl[:7], self.data.ctrl[7:9] = q, finger
        self._mj.mj_forward(self.model, self.data)
        self.stopped = False
        self._image_reads = 0

    def read_joints(self) -> np.ndarray:
        return self.data.qpos[:7] - SIM_JOINT_OFFSET

    def read_gripper(self) -> float:
        return float(self.data.qpos[7] + self.data.qpos[8])

    def command(self, joints: np.ndarray, gripper_width: float | None) -> None:
        """Ramp the joint setpoint from the last one to ``joints`` over one control period."""
        start = self.data.ctrl[:7].copy()
        goal = np.asarray(joints, dtype=float) + SIM_JOINT_OFFSET
        if gripper_width is not None:
            self.data.ctrl[7:9] = np.clip(gripper_width / 2, 0.0, FINGER_MAX)
        for k in range(1, self.n_substeps + 1):
            self.data.ctrl[:7] = start + (goal - start) * k / self.n_substeps
            self._mj.mj_step(self.model, self.data)

    def stop(self) -> None:
        """Hold the current position."""
        self.data.ctrl[:7] = self.data.qpos[:7]
        self.stopped = True

    def read_images(self) -> dict[str, np.ndarray]:
        """One frame per camera; raises RuntimeError once the rehearsed camera failure has begun."""
        self._image_reads += 1
        if self.camera_failure_step is not None and self._image_reads > self.camera_failure_step and self.camera_names:
            raise RuntimeError(f"sim cameras {self.camera_names} deliver no frame (robot.sim_camera_failure_step="
                               f"{self.camera_failure_step})")
        images = {}
        for name in self.camera_names:
            self._renderer.update_scene(self.data, camera=name)
            images[name] = self._renderer.render().copy()
        return images

    def disconnect(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.connected = False
