"""Build LeRobot's ``{suite: {task_id: VectorEnv}}`` from a picklable env factory.

The factory is a ``functools.partial`` of a module-level env class, so ``AsyncVectorEnv`` workers
(``forkserver``) unpickle it by reference and re-import this plugin themselves.
"""

from __future__ import annotations

import functools

import gymnasium as gym
from lerobot.envs.utils import freeze_after_episode_end


def make_vector_env(env_cls, kwargs: dict, n_envs: int, use_async: bool) -> gym.vector.VectorEnv:
    factory = freeze_after_episode_end(functools.partial(env_cls, **kwargs))
    fns = [factory for _ in range(n_envs)]
    if use_async and n_envs > 1:
        return gym.vector.AsyncVectorEnv(
            fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
        )
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
