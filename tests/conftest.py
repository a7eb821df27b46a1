"""Shared fixtures: tiny FDP configs and a small LeRobotDataset written to disk."""

from __future__ import annotations

import os
import subprocess

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import psutil
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_fdp.policy.configuration_fdp import FDPConfig

STATE_DIM, ENV_DIM, ACTION_DIM, IMAGE_SHAPE = 5, 4, 3, (3, 32, 32)
FEATURES = {
    "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV_DIM,)),
    "observation.images.top": PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
}
ACTION_FEATURES = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
TINY = dict(dim_model=32, n_layers=2, n_heads=2, lowdim_hidden_dim=32, lowdim_embed_dim=16, device="cpu")
# The same tiny model as command-line flags for lerobot-train.
TINY_FLAGS = [f"--policy.{key}={value}" for key, value in TINY.items()]


def tiny_config(**overrides) -> FDPConfig:
    return FDPConfig(**{"input_features": dict(FEATURES), "output_features": dict(ACTION_FEATURES), **TINY, **overrides})


def random_batch(batch_size: int = 4, n_obs_steps: int = 2, horizon: int = 16, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.randn(batch_size, n_obs_steps, STATE_DIM, generator=g),
        "observation.environment_state": torch.randn(batch_size, n_obs_steps, ENV_DIM, generator=g),
        "observation.images.top": torch.rand(batch_size, n_obs_steps, *IMAGE_SHAPE, generator=g),
        "action": torch.randn(batch_size, horizon, ACTION_DIM, generator=g).clamp(-1, 1),
    }


def write_dataset(root, episodes: int = 4, frames: int = 24, seed: int = 0, image_offset: float = 0.0,
                  image_size: tuple[int, int] = IMAGE_SHAPE[1:]):
    """A LeRobotDataset whose action is a smooth function of state (and the camera's brightness); its
    camera (``image_size`` (H, W)) shows one uniform colour per frame."""
    from lerobot.datasets import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_DIM,), "names": None},
        "observation.images.top": {
            "dtype": "image",
            "shape": (*image_size, IMAGE_SHAPE[0]),
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    dataset = LeRobotDataset.create("local/tiny", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi)
        for i in range(frames):
            state = np.sin(phase + 0.2 * i + np.arange(STATE_DIM)).astype(np.float32)
            brightness = np.clip(0.5 + 0.4 * state[0] + image_offset, 0, 1)
            image = np.full((*image_size, 3), int(255 * brightness), dtype=np.uint8)
            dataset.add_frame(
                {
                    "observation.state": state,
                    "observation.environment_state": np.cos(phase + 0.1 * i + np.arange(ENV_DIM)).astype(np.float32),
                    "observation.images.top": image,
                    "action": state[:ACTION_DIM] * 0.5,
                    "task": "track the signal",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def run_process_tree(command: list[str], timeout: float, **popen_kwargs) -> subprocess.CompletedProcess:
    """``subprocess.run(command, capture_output=True, text=True, timeout=timeout)``, except that a timeout
    kills every process the command started, not only the command: torchrun starts its workers in
    sessions of their own, so killing torchrun alone leaves a hung rank running after the test."""
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          **popen_kwargs) as proc:
        try:
            stdout, stderr = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            root = psutil.Process(proc.pid)
            tree = [*root.children(recursive=True), root]  # listed before any dies and is re-parented
            for process in tree:
                try:
                    process.kill()
                except psutil.NoSuchProcess:
                    pass
            psutil.wait_procs(tree, timeout=10)
            proc.communicate()
            raise
    return subprocess.CompletedProcess(command, proc.returncode, stdout, stderr)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data") / "tiny")
