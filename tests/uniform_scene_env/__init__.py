"""A LeRobot env type for the tests: the scene of ``conftest.write_dataset``, whose camera shows one
uniform colour (its brightness follows the state), so that ``lerobot-eval`` can roll out a policy
trained on that dataset. ``--env.black=true`` turns the camera black (a failed camera);
``--env.stuck=L`` holds it on brightness ``L`` in [0, 1] (a camera stuck on one colour);
``--env.height`` / ``--env.width``: the camera's size (32x32 by default).

Loaded by LeRobot's CLIs with ``--env.discover_packages_path=uniform_scene_env`` (``tests/`` on
``PYTHONPATH``); ``--env.type=fdp_test_uniform_scene``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

STATE_DIM, ENV_DIM, ACTION_DIM, SIZE = 5, 4, 3, 32


class UniformSceneEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, episode_length: int = 12, black: bool = False, stuck: float | None = None,
                 height: int = SIZE, width: int = SIZE):
        self.episode_length, self.stuck = episode_length, 0.0 if black else stuck
        self.height, self.width = height, width
        self.render_mode = "rgb_array"
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({"top": gym.spaces.Box(0, 255, (height, width, 3), np.uint8)}),
            "agent_pos": gym.spaces.Box(-1, 1, (STATE_DIM,), np.float32),
            "environment_state": gym.spaces.Box(-1, 1, (ENV_DIM,), np.float32),
        })
        self.action_space = gym.spaces.Box(-1, 1, (ACTION_DIM,), np.float32)
        self._max_episode_steps = episode_length

    def _observation(self):
        state = np.sin(self.phase + 0.2 * self.t + np.arange(STATE_DIM)).astype(np.float32)
        brightness = np.clip(0.5 + 0.4 * state[0], 0, 1) if self.stuck is None else self.stuck
        self.frame = np.full((self.height, self.width, 3), int(255 * brightness), dtype=np.uint8)
        env_state = np.cos(self.phase + 0.1 * self.t + np.arange(ENV_DIM)).astype(np.float32)
        return {"pixels": {"top": self.frame}, "agent_pos": state, "environment_state": env_state}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.phase, self.t = float(self.np_random.uniform(0, 2 * np.pi)), 0
        return self._observation(), {"is_success": False}

    def step(self, action):
        self.t += 1
        truncated = self.t >= self.episode_length
        return self._observation(), 0.0, False, truncated, {"is_success": False}

    def render(self):
        return self.frame


@EnvConfig.register_subclass("fdp_test_uniform_scene")
@dataclass
class UniformSceneEnvConfig(EnvConfig):
    task: str = "uniform"
    fps: int = 10
    episode_length: int = 12
    black: bool = False
    stuck: float | None = None
    height: int = SIZE
    width: int = SIZE
    features: dict[str, PolicyFeature] = field(default_factory=lambda: {
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV_DIM,)),
        "pixels/top": PolicyFeature(type=FeatureType.VISUAL, shape=(SIZE, SIZE, 3)),
    })
    features_map: dict[str, str] = field(default_factory=lambda: {
        ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE,
        "pixels/top": "observation.images.top",
    })

    def __post_init__(self):
        self.features["pixels/top"] = PolicyFeature(type=FeatureType.VISUAL, shape=(self.height, self.width, 3))

    @property
    def gym_kwargs(self) -> dict:
        return {"episode_length": self.episode_length, "black": self.black, "stuck": self.stuck,
                "height": self.height, "width": self.width}

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        kwargs = self.gym_kwargs
        vector = gym.vector.SyncVectorEnv([lambda: UniformSceneEnv(**kwargs) for _ in range(n_envs)])
        return {self.type: {0: vector}}
