"""Reading a base checkpoint: its folder, config, weights and normalisation statistics."""

from __future__ import annotations

from pathlib import Path

import torch
from huggingface_hub import snapshot_download
from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline
from lerobot.utils.constants import POLICY_PREPROCESSOR_DEFAULT_NAME
from safetensors.torch import load_file

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


def resolve_checkpoint_dir(path_or_repo: str, marker: str = CONFIG_NAME) -> Path:
    """The folder holding ``marker`` for a local checkpoint dir (``out/checkpoints/last`` or its
    ``pretrained_model``) or a hub repo id (downloaded to the cache)."""
    path = Path(path_or_repo).expanduser()
    if path.is_dir():
        for candidate in (path, path / "pretrained_model"):
            if (candidate / marker).is_file():
                return candidate
        raise FileNotFoundError(
            f"base_path '{path_or_repo}' holds no {marker} (looked in it and in its pretrained_model/)."
        )
    if path.exists() or "/" not in path_or_repo or path_or_repo.startswith((".", "/", "~")):
        raise FileNotFoundError(f"base_path '{path_or_repo}' is neither a checkpoint folder nor a hub repo id.")
    return Path(snapshot_download(repo_id=path_or_repo))


def load_fdp_config(path_or_repo: str):
    """The ``FDPConfig`` saved in a checkpoint; raises if the checkpoint is not an FDP policy."""
    from lerobot.configs import PreTrainedConfig

    from lerobot_fdp.policy.configuration_fdp import FDPConfig

    directory = resolve_checkpoint_dir(path_or_repo)
    config = PreTrainedConfig.from_pretrained(directory)
    if not isinstance(config, FDPConfig):
        raise ValueError(f"base_path '{path_or_repo}' is a '{config.type}' policy, not an 'fdp' one.")
    return config


def load_state_dict(path_or_repo: str) -> dict[str, torch.Tensor]:
    return load_file(resolve_checkpoint_dir(path_or_repo) / WEIGHTS_NAME)


def load_normalizer_stats(path_or_repo: str) -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation statistics of the checkpoint's preprocessor, keyed by feature."""
    config_filename = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
    directory = resolve_checkpoint_dir(path_or_repo, marker=config_filename)
    pipeline = PolicyProcessorPipeline.from_pretrained(directory, config_filename=config_filename)
    for step in pipeline.steps:
        if isinstance(step, NormalizerProcessorStep):
            return {key: dict(stats) for key, stats in (step.stats or {}).items()}
    raise ValueError(f"The preprocessor of '{path_or_repo}' has no normalizer step.")
