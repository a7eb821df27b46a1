"""Record a LeRobotDataset from any LeRobot env type, with the feature names ``lerobot-eval`` feeds a policy.

The env is built the way ``lerobot-eval`` builds it (``lerobot.envs.factory.make_env`` and
``make_env_pre_post_processors``, one env), and every observation goes through LeRobot's
``preprocess_observation`` and the env's own preprocessor, so the dataset's keys are the ones a policy
sees at evaluation: ``observation.image`` (singular) and ``observation.state`` on ``--env.type=pusht``,
``observation.images.top`` and a 14-dim ``observation.state`` on ``--env.type=aloha``, whatever an env
plugin's ``features_map`` gives. Cameras are stored as ``image`` features (height, width, channels;
uint8), vectors as ``float32``. This works for LeRobot's built-in env types and for any installed
``lerobot_env_*`` plugin (``docs/datasets-and-envs.md``).

Actions come from a callable ``act(raw_observation, env) -> action`` (``env`` the unwrapped gymnasium
env, for scripted experts that read its state) or, without one, from the env's action space, seeded.
"""

from __future__ import annotations

import importlib
import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import preprocess_observation
from lerobot.utils.constants import ACTION, OBS_PREFIX

logger = logging.getLogger(__name__)

PROJECT = "lerobot_policy_fdp"
# LeRobot's built-in env types whose gym package this project installs through one of its extras.
EXTRAS = {"pusht": "pusht", "aloha": "aloha"}

DEFAULT_MAX_STEPS = 1000  # per episode, for an env config without episode_length
Act = Callable[[dict, gym.Env], np.ndarray]


def require_env_package(env_cfg: EnvConfig) -> None:
    """Import the gym package of ``env_cfg`` (``gym_pusht`` for ``--env.type=pusht``) or raise a
    ``ModuleNotFoundError`` naming the extra that installs it (``pip install 'lerobot_policy_fdp[pusht]'``),
    or, for other env types, the package LeRobot looks for."""
    if env_cfg.gym_id in gym.registry:
        return
    try:
        importlib.import_module(env_cfg.package_name)
    except ModuleNotFoundError as error:
        if env_cfg.type in EXTRAS:
            hint = f"install the project's extra: pip install '{PROJECT}[{EXTRAS[env_cfg.type]}]'"
        else:
            hint = f"install the package that provides it (LeRobot imports '{env_cfg.package_name}')"
        raise ModuleNotFoundError(
            f"--env.type={env_cfg.type} needs the Python package '{env_cfg.package_name}', which is not "
            f"installed ({error}); {hint}."
        ) from None


def frame_features(observation: dict[str, torch.Tensor], action_dim: int) -> dict[str, dict]:
    """LeRobotDataset features for one processed observation (batch of one): cameras ``(B, C, H, W)``
    become ``image`` features of shape ``(H, W, C)``, vectors ``(B, D)`` ``float32`` of shape ``(D,)``."""
    features = {}
    for key, value in observation.items():
        if not key.startswith(OBS_PREFIX) or not isinstance(value, torch.Tensor):
            continue
        if value.ndim == 4:
            _, channels, height, width = value.shape
            features[key] = {"dtype": "image", "shape": (height, width, channels),
                             "names": ["height", "width", "channels"]}
        elif value.ndim == 2:
            features[key] = {"dtype": "float32", "shape": (value.shape[1],), "names": None}
        else:
            raise ValueError(f"observation '{key}' has shape {tuple(value.shape)}; expected (1, C, H, W) or (1, D).")
    features[ACTION] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    return features


def to_frame(observation: dict[str, torch.Tensor], features: dict[str, dict]) -> dict[str, np.ndarray]:
    """One dataset frame from a processed observation: cameras back to uint8 (H, W, C)."""
    frame = {}
    for key, feature in features.items():
        if key == ACTION:
            continue
        value = observation[key][0]
        if feature["dtype"] == "image":
            frame[key] = (value.permute(1, 2, 0) * 255).round().clamp(0, 255).to(torch.uint8).numpy()
        else:
            frame[key] = value.to(torch.float32).numpy()
    return frame


def record_from_env(
    env_cfg: EnvConfig,
    output: Path,
    episodes: int,
    repo_id: str = "local/from_env",
    act: Act | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    task: str | None = None,
    successes_only: bool = False,
    expert=None,
) -> dict:
    """Roll out ``episodes`` episodes of ``env_cfg`` (seeds ``seed, seed + 1, ...``) and write them to a
    new LeRobotDataset at ``output``. Each episode ends when the env terminates or truncates, or after
    ``max_steps`` (default: the config's ``episode_length``, else ``DEFAULT_MAX_STEPS``). With
    ``successes_only``, an episode whose ``info["is_success"]`` never turned true is discarded and rolling
    out goes on until ``episodes`` are written, in at most ``3 * episodes`` rollouts (a scripted expert's
    demonstrations). Returns ``{"frames", "episodes", "rollouts", "successes"}`` (``episodes`` written;
    ``successes`` counts rollouts whose ``info["is_success"]`` was ever true; ``None`` when the env never
    reports ``is_success``). ``expert``, instead of ``act``: one of the project's scripted experts
    (``reset(env, rng)`` after every ``env.reset``, then ``act(env)``; ``lerobot_fdp.experts``)."""
    from lerobot.datasets import LeRobotDataset

    if episodes < 1:
        raise ValueError(f"episodes={episodes}: expected at least 1.")
    if output.exists():
        raise FileExistsError(f"{output} exists; choose a new output folder.")
    require_env_package(env_cfg)
    vec = make_env(env_cfg, n_envs=1)[env_cfg.type][0]
    env = vec.envs[0]
    env_preprocessor, _ = make_env_pre_post_processors(env_cfg, policy_cfg=None)
    rng = np.random.default_rng(seed)
    limit = max_steps or getattr(env_cfg, "episode_length", None) or DEFAULT_MAX_STEPS
    action_space = env.action_space
    if expert is not None:
        act = lambda _raw, unwrapped: expert.act(unwrapped)  # noqa: E731
    dataset, features = None, None
    frames, successes, reported, written, rollouts = 0, 0, False, 0, 0
    try:
        while written < episodes and rollouts < (3 * episodes if successes_only else episodes):
            episode, rollouts = rollouts, rollouts + 1
            raw, _ = env.reset(seed=seed + episode)
            action_space.seed(int(rng.integers(2**31)))
            if expert is not None:
                expert.reset(env.unwrapped, np.random.default_rng([seed + episode, 12345]))
            succeeded = False
            for length in range(1, limit + 1):
                observation = env_preprocessor(preprocess_observation(raw))
                action = np.asarray(act(raw, env.unwrapped) if act else action_space.sample(), dtype=np.float32)
                if dataset is None:
                    features = frame_features(observation, action.shape[0])
                    dataset = LeRobotDataset.create(repo_id, fps=env_cfg.fps, features=features, root=output,
                                                    robot_type=env_cfg.type, use_videos=False)
                dataset.add_frame({**to_frame(observation, features), ACTION: action,
                                   "task": task or env_cfg.task or env_cfg.type})
                raw, _, terminated, truncated, info = env.step(action)
                if "is_success" in info:
                    reported = True
                    succeeded = succeeded or bool(info["is_success"])
                if terminated or truncated:
                    break
            successes += succeeded
            if successes_only and not succeeded:
                dataset.clear_episode_buffer()
            else:
                frames += length
                dataset.save_episode()
                written += 1
            logger.info("rollout %d: success=%s; %d episodes, %d frames written", episode, succeeded, written, frames)
    finally:
        vec.close()
        if dataset is not None:
            dataset.finalize()
        if written == 0:  # every rollout discarded, or a fault before the first episode: no empty dataset left
            shutil.rmtree(output, ignore_errors=True)
    if written == 0:
        raise ValueError(f"none of {rollouts} rollouts of --env.type={env_cfg.type} succeeded; wrote nothing to {output}")
    return {"frames": frames, "episodes": written, "rollouts": rollouts, "successes": successes if reported else None}
