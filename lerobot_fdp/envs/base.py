"""``FDPSimEnv``: what the Adroit and Metaworld env types share (a ``gym.Env`` over a MuJoCo task).

Observation (a dict, as ``lerobot-eval`` expects):

- ``agent_pos``: robot state, ``(n_robot,)`` float64;
- ``environment_state``: object/task state, ``(n_env,)`` float64;
- ``pixels``: ``{camera: (H, W, 3) uint8}`` (only when cameras are requested).

``render()`` returns one ``(render_size, render_size, 3) uint8`` frame of the video camera
(``lerobot-eval``'s videos; ``render_camera``, by default the suite's). When that camera is one of the
policy's cameras at the policy's image size, the video is the frame the policy was just given rather
than a second render of it (with software rendering a render is most of an evaluation's time:
docs/evaluation.md). A visual shift (``shift``, see ``lerobot_fdp.envs.shifts``) edits what the cameras
see, never the simulation.
Episodes are truncated after ``max_episode_steps`` steps and end early on success unless
``terminate_on_success=False``; ``info["is_success"]`` comes every step.

A suite subclass states its facts as class attributes (tasks, cameras, dims, episode length, video
camera, table region) and implements the hooks in the "suite hooks" section: build the inner env,
reset and step it, split its flat observation, and (optionally) turn camera images upright.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_fdp.envs.cues import ActionCue
from lerobot_fdp.envs.rendering import CameraSpec, FastCameraRenderer
from lerobot_fdp.envs.shifts import SceneInfo, make_shift, non_robot_geoms
from lerobot_fdp.envs.specs import check_choice, placement_scale

Region = tuple[tuple[float, float, float], tuple[float, float, float]]


class FDPSimEnv(gym.Env):
    """One task of a simulated suite with ``agent_pos`` / ``environment_state`` / ``pixels`` observations.

    ``task=None`` and ``max_episode_steps=None`` mean the suite's ``default_task`` and
    ``default_max_episode_steps``.
    """

    # -- suite facts (class attributes of each subclass) ----------------------------------------
    task_label: str  # names the task in error messages, e.g. "adroit task"
    tasks: Iterable[str]  # the valid task names
    default_task: str
    default_max_episode_steps: int
    max_episode_steps_cap: int | None = None  # the inner env's own hard limit on episode length, if any
    camera_specs: dict[str, CameraSpec]  # camera name -> model camera name or free camera
    render_camera: str  # the camera ``render()`` shows
    table_region: Region  # where distractor shifts may put objects
    dims: tuple[int, int, int]  # (n_robot, n_env, action_dim); may depend on the task
    placement_tasks: Iterable[str] | None = None  # tasks whose placement range can be scaled (None: all)

    def __init__(
        self,
        task: str | None = None,
        cameras: tuple[str, ...] | list[str] = (),
        image_height: int = 96,
        image_width: int = 96,
        max_episode_steps: int | None = None,
        terminate_on_success: bool = True,
        shift: str = "none",
        shift_severity: float = 1.0,
        render_size: int = 128,
        placement: str | float = "default",
        render_camera: str | None = None,
        cue: str = "none",
        cue_size: float = 0.25,
    ):
        super().__init__()
        self.task = check_choice(self.task_label, self.default_task if task is None else task, self.tasks)
        self.placement_scale = placement_scale(placement)
        if self.placement_scale != 1.0 and self.placement_tasks is not None and self.task not in self.placement_tasks:
            raise ValueError(
                f"placement {placement!r} is not available for {self.task_label} {self.task!r} (it draws no "
                f"object placement); tasks with a placement range: {', '.join(self.placement_tasks)}"
            )
        self.cameras = tuple(check_choice("camera", c, self.camera_specs) for c in cameras)
        if render_camera is not None:  # else the suite's class attribute
            self.render_camera = check_choice("render camera", render_camera, self.camera_specs)
        self._max_episode_steps = self._check_episode_steps(
            self.default_max_episode_steps if max_episode_steps is None else max_episode_steps
        )
        self.terminate_on_success = terminate_on_success
        self.render_mode = "rgb_array"

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.inner = self._make_inner()
        self.model, self.data = self.inner.model, self.inner.data

        self._policy_renderer = FastCameraRenderer(
            self.model, image_height, image_width, {c: self.camera_specs[c] for c in self.cameras}
        )
        self._video_renderer = FastCameraRenderer(
            self.model, render_size, render_size, {self.render_camera: self.camera_specs[self.render_camera]}
        )
        # The video reuses the policy's frame of its camera when both are the same image.
        self._video_is_observed = self.render_camera in self.cameras and image_height == image_width == render_size
        self._observed: dict[str, np.ndarray] = {}  # the last observation's frames
        self.shift = make_shift(shift, shift_severity, SceneInfo(non_robot_geoms(self.model), self.table_region))
        self.cue = ActionCue(cue, cue_size)  # drawn on every frame before a shift edits it (cues.py)
        self.observation_space, self.action_space = self._spaces(image_height, image_width)
        self._t = 0

    def _check_episode_steps(self, steps: int) -> int:
        cap = self.max_episode_steps_cap
        if cap is not None and not 0 < steps <= cap:
            raise ValueError(f"max_episode_steps must be in 1..{cap}, got {steps}")
        return int(steps)

    def _spaces(self, image_height: int, image_width: int) -> tuple[spaces.Dict, spaces.Box]:
        """Observation and action spaces from ``dims`` and the requested cameras."""
        n_robot, n_env, action_dim = self.dims
        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (n_robot,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (n_env,), np.float64),
        }
        if self.cameras:
            obs_spaces["pixels"] = spaces.Dict(
                {c: spaces.Box(0, 255, (image_height, image_width, 3), np.uint8) for c in self.cameras}
            )
        return spaces.Dict(obs_spaces), spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

    # -- suite hooks ----------------------------------------------------------------------------
    def _make_inner(self):
        """The suite's MuJoCo env for ``self.task`` (with ``model`` and ``data``); warnings are silenced."""
        raise NotImplementedError

    def _reset_inner(self, seed: int | None) -> np.ndarray:
        """Reset the inner env with ``seed`` (placement range scaled by ``self.placement_scale``);
        its flat observation."""
        raise NotImplementedError

    def _step_inner(self, action) -> tuple[np.ndarray, float, bool]:
        """Step the inner env with a policy action; (flat observation, reward, success)."""
        raise NotImplementedError

    def _split(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat observation -> (agent_pos (n_robot,), environment_state (n_env,)), float64."""
        raise NotImplementedError

    def _upright(self, image: np.ndarray, camera: str) -> np.ndarray:
        """A camera's raw frame turned the right way up (as rendered, unless the suite overrides it)."""
        return image

    # -- observations ---------------------------------------------------------------------------
    def _render_camera(self, renderer: FastCameraRenderer, camera: str) -> np.ndarray:
        image = renderer.render(self.data, camera, self.shift.edit_scene)
        return self.shift.edit_image(self.cue.draw(self._upright(image, camera)), camera)

    def _observation(self, flat: np.ndarray) -> dict:
        agent_pos, env_state = self._split(flat)
        obs = {"agent_pos": agent_pos, "environment_state": env_state}
        if self.cameras:
            self._observed = {c: self._render_camera(self._policy_renderer, c) for c in self.cameras}
            obs["pixels"] = dict(self._observed)
        return obs

    # -- gym API --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        flat = self._reset_inner(seed)
        self.shift.reset(seed)
        self.cue.reset(seed)
        self._t = 0
        return self._observation(flat), {"is_success": False}

    def step(self, action):
        flat, reward, success = self._step_inner(action)
        self._t += 1
        self.shift.step()
        self.cue.executed(action)
        terminated = success and self.terminate_on_success
        truncated = self._t >= self._max_episode_steps
        info = {"is_success": success}
        return self._observation(flat), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray:
        if self._video_is_observed and self.render_camera in self._observed:
            return self._observed[self.render_camera].copy()
        return self._render_camera(self._video_renderer, self.render_camera)

    def close(self) -> None:
        self._policy_renderer.close()
        self._video_renderer.close()
        self.inner.close()
