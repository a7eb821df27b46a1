"""Adroit hand tasks (gymnasium-robotics ``AdroitHand*-v1``) with FDP's three observation modalities.

``agent_pos`` is the first ``n_robot`` entries of the gymnasium-robotics observation (hand + arm joint
positions; Hammer also the last 6 clipped qvel), ``environment_state`` the rest; the split is the
paper's environment table (``specs.ADROIT_DIMS``). Episodes last ``specs.ADROIT_MAX_EPISODE_STEPS``
(the paper's "Max. Len.") and end early on success unless ``terminate_on_success=False``. Success
(``info["is_success"]``) is gymnasium-robotics' except Hammer, where the paper loosens the nail
threshold ("0.2 instead of 0.1"; gymnasium-robotics uses 0.01 m, so we use 0.02 m). Cameras are
``specs.ADROIT_CAMERAS``; ``render()`` shows ``corner``. The rest is ``FDPSimEnv``'s (``envs.base``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import mujoco
import numpy as np

from lerobot_fdp.envs.base import FDPSimEnv
from lerobot_fdp.envs.rendering import CameraSpec, FreeCamera
from lerobot_fdp.envs.specs import (
    ADROIT_CAMERAS,
    ADROIT_DIMS,
    ADROIT_FPS,
    ADROIT_MAX_EPISODE_STEPS,
    ADROIT_PLACEMENT_TASKS,
)

HAMMER_SUCCESS_DISTANCE = 0.02


@dataclass(frozen=True)
class AdroitTask:
    """One Adroit task: its gymnasium-robotics class and what it asks for (its dims: ``ADROIT_DIMS``)."""

    env_class: str  # "module:Class"
    description: str
    # What the inner env's reset draws uniformly, as gymnasium-robotics' ``reset_model`` states it:
    # (model array, id attribute of the inner env, coordinate, low, high). ``placement`` scales each
    # range about its centre.
    placement: tuple[tuple[str, str, int, float, float], ...] = field(default=())


ADROIT_TASKS: dict[str, AdroitTask] = {
    "door": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_door:AdroitHandDoorEnv",
        "Undo the latch and swing the door open.",
        placement=(
            ("body_pos", "door_body_id", 0, -0.3, -0.2),
            ("body_pos", "door_body_id", 1, 0.25, 0.35),
            ("body_pos", "door_body_id", 2, 0.252, 0.35),
        ),
    ),
    "hammer": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_hammer:AdroitHandHammerEnv",
        "Pick up the hammer and drive the nail into the board.",
    ),
    "pen": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_pen:AdroitHandPenEnv",
        "Reposition the pen to match the orientation of the target.",
    ),
    "relocate": AdroitTask(
        "gymnasium_robotics.envs.adroit_hand.adroit_relocate:AdroitHandRelocateEnv",
        "Pick up the ball and move it to the target position.",
        placement=(
            ("body_pos", "obj_body_id", 0, -0.15, 0.15),
            ("body_pos", "obj_body_id", 1, -0.15, 0.3),
            ("site_pos", "target_obj_site_id", 0, -0.2, 0.2),
            ("site_pos", "target_obj_site_id", 1, -0.2, 0.2),
            ("site_pos", "target_obj_site_id", 2, 0.15, 0.35),
        ),
    ),
}


def _camera_spec(view: str | dict) -> CameraSpec:
    """A ``specs.ADROIT_CAMERAS`` entry as a renderer camera: a model camera name or a ``FreeCamera``."""
    return view if isinstance(view, str) else FreeCamera(**view)


def _load_class(path: str):
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


class AdroitFDPEnv(FDPSimEnv):
    """One Adroit task with ``agent_pos`` / ``environment_state`` / ``pixels`` observations."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": ADROIT_FPS}
    task_label = "adroit task"
    tasks = ADROIT_DIMS
    default_task = "door"
    default_max_episode_steps = ADROIT_MAX_EPISODE_STEPS
    camera_specs = {name: _camera_spec(view) for name, view in ADROIT_CAMERAS.items()}
    render_camera = "corner"
    table_region = ((-0.3, -0.25, 0.0), (0.3, 0.25, 0.0))
    placement_tasks = ADROIT_PLACEMENT_TASKS

    @property
    def dims(self) -> tuple[int, int, int]:
        return ADROIT_DIMS[self.task]

    @property
    def spec_task(self) -> AdroitTask:
        return ADROIT_TASKS[self.task]

    @property
    def task_description(self) -> str:
        return self.spec_task.description

    def _make_inner(self):
        return _load_class(self.spec_task.env_class)()

    def _reset_inner(self, seed: int | None) -> np.ndarray:
        flat = self.inner.reset(seed=seed)[0]
        if self.placement_scale == 1.0:
            return flat
        for array, id_attr, axis, low, high in self.spec_task.placement:
            values = getattr(self.model, array)[getattr(self.inner, id_attr)]
            centre = (low + high) / 2
            values[axis] = centre + self.placement_scale * (values[axis] - centre)
        mujoco.mj_forward(self.model, self.data)
        return self.inner._get_obs()

    def _step_inner(self, action) -> tuple[np.ndarray, float, bool]:
        flat, reward, *_ = self.inner.step(np.asarray(action, dtype=np.float64).reshape(-1))
        return flat, reward, self.is_success()

    def _split(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.dims[0]
        return flat[:n].astype(np.float64), flat[n:].astype(np.float64)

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
