"""Metaworld v3 tasks with FDP's three observation modalities (``--env.type=fdp_metaworld``).

Why not LeRobot's built-in ``--env.type=metaworld``: it exposes only ``agent_pos`` (hand xyz + gripper,
4 dims) and one 480x480 ``corner2`` image rendered with MuJoCo's slow default settings; it has no
``environment_state``, no state-only mode, no camera choice or size, and never exposes the raw 39-dim
observation the shipped scripted experts need. FDP's Metaworld experiments need the object/goal state
as a separate modality and small fast cameras, so this env type wraps Metaworld directly.

Observation: ``agent_pos`` ``(4,)`` = hand xyz + gripper opening; ``environment_state`` ``(17,)`` =
two object poses (xyz + quaternion, 14) + goal xyz (3) (the 39-dim observation without its copy of the
previous frame); ``pixels`` ``{camera: (H, W, 3) uint8}`` from the model's cameras. ``raw_obs`` keeps the
full 39-dim observation for the experts. Episodes last 500 steps (Metaworld's ``max_path_length``) and
end on success; ``info["is_success"]`` is Metaworld's ``success``. Seeds randomise object and goal
positions (``reset(seed=...)``).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_fdp.envs.rendering import FastCameraRenderer
from lerobot_fdp.envs.shifts import SceneInfo, make_shift, non_robot_geoms
from lerobot_fdp.envs.specs import (
    METAWORLD_CAMERA_NAMES,
    METAWORLD_DIMS,
    METAWORLD_FPS,
    METAWORLD_MAX_EPISODE_STEPS,
    METAWORLD_TASKS,
    check_choice,
)

_RENDER_CAMERA = "corner"
_UPSIDE_DOWN = {"corner", "corner2", "corner3"}  # these model cameras render rotated by 180 degrees
_TABLE_REGION = ((-0.35, 0.45, 0.0), (0.35, 0.85, 0.0))


def state_split(raw_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """39-dim Metaworld observation -> (agent_pos (4,), environment_state (17,))."""
    return raw_obs[:4].copy(), np.concatenate([raw_obs[4:18], raw_obs[36:39]])


class MetaworldFDPEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}

    def __init__(
        self,
        task: str = "push-v3",
        cameras: tuple[str, ...] | list[str] = (),
        image_height: int = 96,
        image_width: int = 96,
        max_episode_steps: int = METAWORLD_MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        shift: str = "none",
        shift_severity: float = 1.0,
        render_size: int = 128,
    ):
        super().__init__()
        import metaworld  # heavy: imported only when an env is built

        self.task = check_choice("metaworld task", task, METAWORLD_TASKS)
        self.task_description = f"Metaworld {task.removesuffix('-v3').replace('-', ' ')}"
        self.cameras = tuple(check_choice("camera", c, METAWORLD_CAMERA_NAMES) for c in cameras)
        if not 0 < max_episode_steps <= METAWORLD_MAX_EPISODE_STEPS:
            raise ValueError(f"max_episode_steps must be in 1..{METAWORLD_MAX_EPISODE_STEPS}, got {max_episode_steps}")
        self._max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = terminate_on_success
        self.render_mode = "rgb_array"

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mt1 = metaworld.MT1(task, seed=42)
            self.inner = mt1.train_classes[task]()
            self.inner.set_task(mt1.train_tasks[0])
        self.inner._freeze_rand_vec = False  # new object/goal positions every reset ...
        self.inner.seeded_rand_vec = True  # ... drawn from the seeded RNG
        self.model, self.data = self.inner.model, self.inner.data

        self._policy_renderer = FastCameraRenderer(
            self.model, image_height, image_width, {c: c for c in self.cameras}
        )
        self._video_renderer = FastCameraRenderer(self.model, render_size, render_size, {_RENDER_CAMERA: _RENDER_CAMERA})
        self.shift = make_shift(shift, shift_severity, SceneInfo(non_robot_geoms(self.model), _TABLE_REGION))

        n_robot, n_env, action_dim = METAWORLD_DIMS
        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (n_robot,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (n_env,), np.float64),
        }
        if self.cameras:
            obs_spaces["pixels"] = spaces.Dict(
                {c: spaces.Box(0, 255, (image_height, image_width, 3), np.uint8) for c in self.cameras}
            )
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.raw_obs = np.zeros(39)
        self._t = 0

    def _render_camera(self, renderer: FastCameraRenderer, camera: str) -> np.ndarray:
        image = renderer.render(self.data, camera, self.shift.edit_scene)
        if camera in _UPSIDE_DOWN:
            image = np.ascontiguousarray(image[::-1, ::-1])
        return self.shift.edit_image(image, camera)

    def _observation(self) -> dict:
        agent_pos, env_state = state_split(self.raw_obs)
        obs = {"agent_pos": agent_pos, "environment_state": env_state}
        if self.cameras:
            obs["pixels"] = {c: self._render_camera(self._policy_renderer, c) for c in self.cameras}
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.inner.seed(seed)
        raw, _ = self.inner.reset(seed=seed)
        self.raw_obs = np.asarray(raw, dtype=np.float64)
        self.shift.reset(seed)
        self._t = 0
        return self._observation(), {"is_success": False}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        raw, reward, _, _, info = self.inner.step(action)
        self.raw_obs = np.asarray(raw, dtype=np.float64)
        self._t += 1
        self.shift.step()
        success = bool(info.get("success", 0.0))
        terminated = success and self.terminate_on_success
        truncated = self._t >= self._max_episode_steps
        return self._observation(), float(reward), bool(terminated), bool(truncated), {"is_success": success}

    def render(self) -> np.ndarray:
        return self._render_camera(self._video_renderer, _RENDER_CAMERA)

    def close(self) -> None:
        self._policy_renderer.close()
        self._video_renderer.close()
        self.inner.close()
