"""Pre/post-processors of the FDP policy: LeRobot's default pipeline (rename, batch, device,
normalise / unnormalise), with the frozen base's statistics kept in the residual phase."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_fdp.policy.base_checkpoint import pinned_base_stats
from lerobot_fdp.policy.configuration_fdp import FDPConfig


def make_fdp_pre_post_processors(
    config: FDPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's default pipelines. In the residual phase they normalise with the base's
    ``normalization_mapping`` (a base-defined field, adopted here if the policy has not been built
    yet), and the action and every feature the base checkpoint was trained on with the base's
    statistics, not this dataset's (``base_checkpoint.pinned_base_stats``)."""
    config.adopt_base_architecture()
    return make_default_pre_post_processors(config, pinned_base_stats(config, dataset_stats))
