"""Pre/post-processors of the FDP policy: LeRobot's default pipeline (rename, batch, device,
normalise / unnormalise), with the frozen base's statistics kept in the residual phase."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors
from lerobot.utils.constants import ACTION

from lerobot_fdp.policy.base_checkpoint import load_fdp_config, load_normalizer_stats
from lerobot_fdp.policy.configuration_fdp import FDPConfig


def make_fdp_pre_post_processors(
    config: FDPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's default pipelines. In the residual phase the action and every feature the base
    checkpoint was trained on are normalised with the base's statistics, not this dataset's, so
    the frozen base sees exactly what it was trained on (also when adapting to a new dataset)."""
    return make_default_pre_post_processors(config, pinned_base_stats(config, dataset_stats))


def pinned_base_stats(config: FDPConfig, dataset_stats):
    """``dataset_stats`` with the base checkpoint's statistics for the features it was trained on."""
    source = config.base_path or config.base_source
    if config.phase != "residual" or source is None or dataset_stats is None:
        return dataset_stats
    base_config = load_fdp_config(source)
    base_stats = load_normalizer_stats(source)
    stats = dict(dataset_stats)
    for key in (ACTION, *base_config.used_keys):
        stats[key] = base_stats[key]
    return stats
