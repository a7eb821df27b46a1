"""Observation encoders for the DiT policies: one untrained ResNet-18 per camera, one MLP per vector.

Every observation tensor is ``(B, T, *shape)`` with ``T = n_obs_steps``. Encodings of all
modalities across the observation horizon are concatenated into one conditioning vector.
"""

from __future__ import annotations

import torch
import torchvision
from lerobot.configs.types import FeatureType, PolicyFeature
from torch import Tensor, nn


def module_key(feature_key: str) -> str:
    """A feature key usable as an ``nn.ModuleDict`` key (no dots)."""
    return feature_key.replace(".", "_")


class ResNet18Encoder(nn.Module):
    """Untrained ResNet-18 with GroupNorm (stable under EMA and small batches). (N, 3, h, w) -> (N, 512)."""

    out_dim = 512

    def __init__(self):
        super().__init__()
        backbone = torchvision.models.resnet18(weights=None, norm_layer=lambda c: nn.GroupNorm(c // 16, c))
        backbone.fc = nn.Identity()
        self.backbone = backbone

    def initialize_weights(self) -> None:
        """torchvision's ResNet init, stated: Kaiming-normal convs (fan-out, ReLU), unit GroupNorms."""
        for module in self.backbone.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.GroupNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, images: Tensor) -> Tensor:
        # channels_last lets oneDNN's convolutions skip layout reorders (~20% faster forward on CPU)
        return self.backbone(images.contiguous(memory_format=torch.channels_last))  # (N, 3, h, w) -> (N, 512)


class VectorEncoder(nn.Module):
    """MLP for a low-dimensional modality (proprioception, environment state, ...). (N, d) -> (N, e)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.out_dim = out_dim
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.Mish(), nn.Linear(hidden_dim, out_dim))

    def initialize_weights(self) -> None:
        """PyTorch's default ``nn.Linear`` init, stated: Kaiming-uniform weights, fan-in uniform biases."""
        for layer in (self.mlp[0], self.mlp[-1]):
            layer.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)  # (N, d) -> (N, e)


class ObservationEncoder(nn.Module):
    """Encodes the features it owns and concatenates them over time. {key: (B, T, ...)} -> (B, T * E).

    ``drop`` maps feature keys to a (B,) bool mask; masked samples get the feature's learned null
    embedding instead (classifier-free guidance).
    """

    def __init__(
        self,
        features: dict[str, PolicyFeature],
        n_obs_steps: int,
        hidden_dim: int,
        embed_dim: int,
        droppable: tuple[str, ...] = (),
    ):
        super().__init__()
        self.keys = list(features)
        self.encoders = nn.ModuleDict()
        for key, feature in features.items():
            if feature.type is FeatureType.VISUAL:
                self.encoders[module_key(key)] = ResNet18Encoder()
            else:
                self.encoders[module_key(key)] = VectorEncoder(feature.shape[0], hidden_dim, embed_dim)
        # Only droppable features get a null embedding: every parameter must take part in the
        # loss, or distributed data parallel training stalls on unused parameters.
        self.null_embeddings = nn.ParameterDict(
            {module_key(k): nn.Parameter(torch.zeros(self.encoders[module_key(k)].out_dim)) for k in droppable}
        )
        self.out_dim = n_obs_steps * sum(encoder.out_dim for encoder in self.encoders.values())
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """Every encoder's init (see each encoder's ``initialize_weights``); null embeddings start at zero."""
        for encoder in self.encoders.values():
            encoder.initialize_weights()
        for null in self.null_embeddings.values():
            nn.init.zeros_(null)

    def forward(self, observations: dict[str, Tensor], drop: dict[str, Tensor] | None = None) -> Tensor:
        encodings = []
        for key in self.keys:
            x = observations[key]  # (B, T, C, h, w) or (B, T, d)
            batch, steps = x.shape[:2]
            encoding = self.encoders[module_key(key)](x.flatten(0, 1)).unflatten(0, (batch, steps))  # (B, T, E_key)
            if drop is not None and key in drop:
                null = self.null_embeddings[module_key(key)].expand_as(encoding)  # (B, T, E_key)
                encoding = torch.where(drop[key][:, None, None], null, encoding)  # (B, T, E_key)
            encodings.append(encoding)
        return torch.cat(encodings, dim=-1).flatten(1)  # (B, T, E) -> (B, T * E)
