"""Adroit hand tasks (gymnasium-robotics ``AdroitHand*-v1``) with FDP's three observation modalities.

Observation (a dict, as ``lerobot-eval`` expects):

- ``agent_pos``: robot joints, ``(n_robot,)`` float64: the first ``n_robot`` entries of the
  gymnasium-robotics observation (hand + arm joint positions; Hammer also the last 6 clipped qvel);
- ``environment_state``: object/task state, ``(n_env,)`` float64: the rest of that observation;
- ``pixels``: ``{camera: (H, W, 3) uint8}`` (only when cameras are requested).

The split follows the paper's environment table (env + robot dims): Door 12 + 27, Hammer 13 + 33,
Pen 21 + 24, Relocate 9 + 30. Episodes last 475 steps (the paper's "Max. Len."; gymnasium-robotics
registers 200) and end early on success unless ``terminate_on_success=False``. Success
(``info["is_success"]``) is gymnasium-robotics' except Hammer, where the paper loosens the nail
threshold ("0.2 instead of 0.1"; gymnasium-robotics uses 0.01 m, so we use 0.02 m). One step is
5 physics steps of 2 ms: 100 steps per second (``fps=100``).
"""

from __future__ import annotations

import importlib
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_fdp.envs.rendering import FastCameraRenderer, FreeCamera
from lerobot_fdp.envs.shifts import SceneInfo, make_shift, non_robot_geoms

from lerobot_fdp.envs.specs import ADROIT_FPS, ADROIT_MAX_EPISODE_STEPS, check_choice

HAMMER_SUCCESS_DISTANCE = 0.02


@dataclass(frozen=True)
class AdroitTask:
    """One Adroit task: its gymnasium-robotics class and the paper's robot/env split."""

    env_class: str  # "module:Class"
    n_robot: int
    n_env: int
    action_dim: int
    description: str


ADROIT_TASKS: dict[str, AdroitTask] = {
    "door": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_door:AdroitHandDoorEnv", 27, 12, 28,
        "Undo the latch and swing the door open.",
    ),
    "hammer": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_hammer:AdroitHandHammerEnv", 33, 13, 26,
        "Pick up the hammer and drive the nail into the board.",
    ),
    "pen": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_pen:AdroitHandPenEnv", 24, 21, 24,
        "Reposition the pen to match the orientation of the target.",
    ),
    "relocate": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_relocate:AdroitHandRelocateEnv", 30, 9, 30,
        "Pick up the ball and move it to the target position.",
    ),
}

# Camera presets: model cameras by name, or free cameras (render-only viewpoints).
ADROIT_CAMERAS = {
    "front": "fixed",  # the model's 45-degree front camera
    "wide": "vil_camera",  # the same direction, further back
    "top": FreeCamera(lookat=(0.0, 0.05, 0.15), distance=1.15, azimuth=90.0, elevation=-89.0),
    "corner": FreeCamera(lookat=(0.0, 0.0, 0.2), distance=1.2, azimuth=45.0, elevation=-30.0),
}
_RENDER_CAMERA = "corner"  # what env.render() shows (lerobot-eval's videos)
_TABLE_REGION = ((-0.3, -0.25, 0.0), (0.3, 0.25, 0.0))


def check_adroit_task(task: str) -> AdroitTask:
    return ADROIT_TASKS[check_choice("adroit task", task, ADROIT_TASKS)]


def check_cameras(cameras: list[str] | tuple[str, ...], valid) -> tuple[str, ...]:
    return tuple(check_choice("camera", cam, valid) for cam in cameras)


def _load_class(path: str):
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


class AdroitFDPEnv(gym.Env):
    """One Adroit task with ``agent_pos`` / ``environment_state`` / ``pixels`` observations."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": ADROIT_FPS}

    def __init__(
        self,
        task: str = "door",
        cameras: tuple[str, ...] | list[str] = (),
        image_height: int = 96,
        image_width: int = 96,
        max_episode_steps: int = ADROIT_MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        shift: str = "none",
        shift_severity: float = 1.0,
        render_size: int = 128,
    ):
        super().__init__()
        self.spec_task = check_adroit_task(task)
        self.task = task
        self.task_description = self.spec_task.description
        self.cameras = check_cameras(list(cameras), ADROIT_CAMERAS)
        self._max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = terminate_on_success
        self.render_mode = "rgb_array"

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.inner = _load_class(self.spec_task.env_class)()
        self.model, self.data = self.inner.model, self.inner.data

        self._policy_renderer = FastCameraRenderer(
            self.model, image_height, image_width, {c: ADROIT_CAMERAS[c] for c in self.cameras}
        )
        self._video_renderer = FastCameraRenderer(
            self.model, render_size, render_size, {_RENDER_CAMERA: ADROIT_CAMERAS[_RENDER_CAMERA]}
        )
        self.shift = make_shift(shift, shift_severity, SceneInfo(non_robot_geoms(self.model), _TABLE_REGION))

        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (self.spec_task.n_robot,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (self.spec_task.n_env,), np.float64),
        }
        if self.cameras:
            obs_spaces["pixels"] = spaces.Dict(
                {c: spaces.Box(0, 255, (image_height, image_width, 3), np.uint8) for c in self.cameras}
            )
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (self.spec_task.action_dim,), np.float32)
        self._t = 0

    # -- observations ---------------------------------------------------------------------------
    def _render_camera(self, renderer: FastCameraRenderer, camera: str) -> np.ndarray:
        image = renderer.render(self.data, camera, self.shift.edit_scene)
        return self.shift.edit_image(image, camera)

    def _observation(self, flat: np.ndarray) -> dict:
        n = self.spec_task.n_robot
        obs = {"agent_pos": flat[:n].astype(np.float64), "environment_state": flat[n:].astype(np.float64)}
        if self.cameras:
            obs["pixels"] = {c: self._render_camera(self._policy_renderer, c) for c in self.cameras}
        return obs

    def is_success(self) -> bool:
        inner = self.inner
        if self.task == "door":
            return bool(self.data.qpos[inner.door_hinge_addrs] >= 1.35)
        if self.task == "hammer":
            nail = self.data.site_xpos[inner.target_obj_site_id]
            goal = self.data.site_xpos[inner.goal_site_id]
            return bool(np.linalg.norm(nail - goal) < HAMMER_SUCCESS_DISTANCE)
        if self.task == "relocate":
            obj = self.data.xpos[inner.obj_body_id]
            return bool(np.linalg.norm(obj - self.data.site_xpos[inner.target_obj_site_id]) < 0.1)
        # pen
        flat = inner._get_obs()
        obj_pos = self.data.xpos[inner.obj_body_id]
        goal_distance = np.linalg.norm(obj_pos - self.data.site_xpos[inner.eps_ball_site_id])
        orien_similarity = float(np.dot(flat[33:36], flat[36:39]))
        return bool(goal_distance < 0.075 and orien_similarity > 0.95)

    # -- gym API --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        flat, _ = self.inner.reset(seed=seed)
        self.shift.reset(seed)
        self._t = 0
        return self._observation(flat), {"is_success": False}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        flat, reward, _, _, _ = self.inner.step(action)
        self._t += 1
        self.shift.step()
        success = self.is_success()
        terminated = success and self.terminate_on_success
        truncated = self._t >= self._max_episode_steps
        info = {"is_success": success}
        return self._observation(flat), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray:
        return self._render_camera(self._video_renderer, _RENDER_CAMERA)

    def close(self) -> None:
        self._policy_renderer.close()
        self._video_renderer.close()
        self.inner.close()
