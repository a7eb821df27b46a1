"""Metaworld v3 tasks with FDP's three observation modalities (``--env.type=fdp_metaworld``).

Why not LeRobot's built-in ``--env.type=metaworld``: it exposes only ``agent_pos`` (hand xyz + gripper,
4 dims) and one 480x480 ``corner2`` image rendered with MuJoCo's slow default settings; it has no
``environment_state``, no state-only mode, no camera choice or size, and never exposes the raw 39-dim
observation the shipped scripted experts need. FDP's Metaworld experiments need the object/goal state
as a separate modality and small fast cameras, so this env type wraps Metaworld directly.

Observation: ``agent_pos`` ``(4,)`` = hand xyz + gripper opening; ``environment_state`` ``(17,)`` =
two object poses (xyz + quaternion, 14) + goal xyz (3) (the 39-dim observation without its copy of the
previous frame); ``pixels`` ``{camera: (H, W, 3) uint8}`` from the model's cameras. ``raw_obs`` keeps the
full 39-dim observation for the experts. Episodes last ``specs.METAWORLD_MAX_EPISODE_STEPS``
(Metaworld's ``max_path_length``) and end on success; ``info["is_success"]`` is Metaworld's ``success``.
Seeds randomise object and goal positions (``reset(seed=...)``) within the task's
``_random_reset_space``, which ``placement`` scales about its centre. The rest is ``FDPSimEnv``'s
(``envs.base``).
"""

from __future__ import annotations

import functools

import numpy as np

from lerobot_fdp.envs.base import FDPSimEnv
from lerobot_fdp.envs.specs import (
    METAWORLD_CAMERA_NAMES,
    METAWORLD_DIMS,
    METAWORLD_FPS,
    METAWORLD_MAX_EPISODE_STEPS,
    METAWORLD_TASKS,
)

_UPSIDE_DOWN = {"corner", "corner2", "corner3"}  # these model cameras render rotated by 180 degrees


def state_split(raw_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """39-dim Metaworld observation -> (agent_pos (4,), environment_state (17,))."""
    return raw_obs[:4].copy(), np.concatenate([raw_obs[4:18], raw_obs[36:39]])


def scaled_box(box, scale: float):
    """``box`` scaled by ``scale`` about its centre (a gymnasium ``Box`` of the same dtype)."""
    from gymnasium.spaces import Box

    centre, half = (box.high + box.low) / 2, (box.high - box.low) / 2
    return Box(centre - scale * half, centre + scale * half, dtype=box.dtype)


@functools.cache
def task_benchmark(task: str):
    """``(env class, its first training task)`` of Metaworld's MT1 benchmark for ``task`` (seed 42).

    Built once per process: ``metaworld.MT1`` builds the task's env and resets it 50 times to draw
    its goals (~1 s), and it is the same for every env of a vector env. It restores numpy's global
    random state, so building it once changes nothing downstream.
    """
    import metaworld  # heavy: imported only when an env is built

    mt1 = metaworld.MT1(task, seed=42)
    return mt1.train_classes[task], mt1.train_tasks[0]


class MetaworldFDPEnv(FDPSimEnv):
    """One Metaworld v3 task with ``agent_pos`` / ``environment_state`` / ``pixels`` observations.

    ``raw_obs`` is the inner env's last 39-dim observation (zeros before the first reset).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}
    task_label = "metaworld task"
    tasks = METAWORLD_TASKS
    default_task = "push-v3"
    default_max_episode_steps = max_episode_steps_cap = METAWORLD_MAX_EPISODE_STEPS
    camera_specs = {c: c for c in METAWORLD_CAMERA_NAMES}
    render_camera = "corner"
    table_region = ((-0.35, 0.45, 0.0), (0.35, 0.85, 0.0))
    dims = METAWORLD_DIMS

    @property
    def task_description(self) -> str:
        return f"Metaworld {self.task.removesuffix('-v3').replace('-', ' ')}"

    def _make_inner(self):
        env_class, first_task = task_benchmark(self.task)
        inner = env_class()
        inner.set_task(first_task)
        inner._freeze_rand_vec = False  # new object/goal positions every reset ...
        inner.seeded_rand_vec = True  # ... drawn from the seeded RNG
        inner._random_reset_space = scaled_box(inner._random_reset_space, self.placement_scale)
        self.raw_obs = np.zeros(inner.observation_space.shape)
        return inner

    def _reset_inner(self, seed: int | None) -> np.ndarray:
        if seed is not None:
            self.inner.seed(seed)
        raw, _ = self.inner.reset(seed=seed)
        self.raw_obs = np.asarray(raw, dtype=np.float64)
        return self.raw_obs

    def _step_inner(self, action) -> tuple[np.ndarray, float, bool]:
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        raw, reward, _, _, info = self.inner.step(action)
        self.raw_obs = np.asarray(raw, dtype=np.float64)
        return self.raw_obs, reward, bool(info.get("success", 0.0))

    def _split(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return state_split(flat)

    def _upright(self, image: np.ndarray, camera: str) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if camera in _UPSIDE_DOWN else image
