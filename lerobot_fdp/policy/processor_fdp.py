"""Pre/post-processors of the FDP policy: LeRobot's default pipeline (rename, batch, device,
normalise / unnormalise) with the cameras resized to the policy's ``resize_shape`` before the
normaliser, and the frozen base's statistics kept in the residual phase."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_fdp.policy.base_checkpoint import pinned_base_stats
from lerobot_fdp.policy.configuration_fdp import FDPConfig


def resize_images(images: torch.Tensor, shape: tuple[int, int] | list[int]) -> torch.Tensor:
    """Images (..., C, H, W) resized to ``shape`` (h, w): bilinear with antialiasing (torchvision's
    ``Resize`` on tensors, as LeRobot's diffusion policy resizes). Same dtype out; an image already of
    that size is returned as it is.

    A channel of one value over all its pixels comes out exactly that value: interpolation's rounding
    leaves it off by about one ulp (a 0.5 frame as 0.49999997 to 0.50000006), which would make a camera
    stuck on one colour look like a picture to the constant-frame check (``input_health``)."""
    height, width = (int(s) for s in shape)
    if tuple(images.shape[-2:]) == (height, width):
        return images
    leading, (channels, rows, columns) = images.shape[:-3], images.shape[-3:]
    flat = images.reshape(-1, channels, rows, columns)
    floating = flat if flat.is_floating_point() else flat.float()
    resized = F.interpolate(floating, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    low, high = floating.amin(dim=(-2, -1), keepdim=True), floating.amax(dim=(-2, -1), keepdim=True)  # (N, C, 1, 1)
    resized = torch.where(low == high, low, resized)  # (N, C, h, w)
    if not flat.is_floating_point():
        info = torch.iinfo(flat.dtype)
        resized = resized.round().clamp(info.min, info.max).to(flat.dtype)
    return resized.reshape(*leading, channels, height, width)


@dataclass
class FDPImageResizeProcessorStep(ObservationProcessorStep):
    """Resizes each camera to the (H, W) the policy reads it at (``FDPConfig.resolve_image_shapes``).

    It sits in the preprocessor, so every route into the policy (``lerobot-train``'s batches
    (B, T, C, H, W), ``lerobot-eval``/``lerobot-rollout``/``lerobot-record``'s frames (B, C, H, W))
    passes it and the networks see the same tensors. Frames already at that size pass unchanged.
    Saved in ``policy_preprocessor.json`` by class path (``lerobot_fdp.policy.processor_fdp``), so a
    checkpoint's preprocessor needs no registry entry to load.
    """

    image_shapes: dict[str, list[int]] = field(default_factory=dict)  # camera key -> [H, W]

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key, shape in self.image_shapes.items():
            image = observation.get(key)
            if isinstance(image, torch.Tensor):
                observation[key] = resize_images(image, shape)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"image_shapes": {key: [int(s) for s in shape] for key, shape in self.image_shapes.items()}}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observations = features.get(PipelineFeatureType.OBSERVATION, {})
        for key, shape in self.image_shapes.items():
            if key in observations:
                feature = observations[key]
                observations[key] = PolicyFeature(type=feature.type, shape=(feature.shape[0], *shape))
        return features


def make_fdp_pre_post_processors(
    config: FDPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's default pipelines (rename, batch, device, normalise; unnormalise, to CPU), with
    ``FDPImageResizeProcessorStep`` before the normaliser for the cameras the policy reads. In the
    residual phase they use the base's ``resize_shape`` and ``normalization_mapping`` (base-defined
    fields, adopted here if the policy has not been built yet), and normalise the action and every
    feature the base checkpoint was trained on with the base's statistics, not this dataset's
    (``base_checkpoint.pinned_base_stats``)."""
    config.resolve_image_shapes()  # adopts the base's architecture first
    steps = make_default_policy_processor_steps(config, pinned_base_stats(config, dataset_stats))
    input_steps = [steps.rename_observations, steps.add_batch_dim, steps.to_device]
    image_shapes = {}
    if config.image_features:  # (no features yet: processors built before the policy, nothing to resize)
        used = set(config.used_keys)  # a base's unread cameras pass as they are (the networks ignore them)
        image_shapes = {key: list(f.shape[1:]) for key, f in config.image_features.items() if key in used}
    if image_shapes:
        input_steps.append(FDPImageResizeProcessorStep(image_shapes=image_shapes))
    input_steps.append(steps.normalize)
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])
