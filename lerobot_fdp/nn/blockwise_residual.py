"""FDP's block-wise residual (paper Fig. [c]): a ViT over observation tokens whose block outputs
are mapped by zero-initialised layers onto the frozen base DiT's action tokens.

Shapes: ``B`` batch, ``T`` observation steps, ``K`` modalities, ``S = T * K`` observation tokens,
``H`` action horizon, ``A`` action dim, ``D`` width.
"""

from __future__ import annotations

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from torch import Tensor, nn

from lerobot_fdp.nn.dit import (
    DiTBlock,
    TimestepEncoder,
    init_dit_blocks_,
    init_linear_,
    init_timestep_encoder_,
    zero_module,
)
from lerobot_fdp.nn.encoders import module_key


class ObservationTokenizer(nn.Module):
    """One token per modality and observation step. {key: (B, T, ...)} -> (B, T * K, D).

    Images use a patch embedding whose patch is the whole image (a strided conv = one linear map
    of the flattened image); vectors a linear layer. A learned embedding marks each (step, key).
    The image is the camera as the policy reads it (``feature.shape``, or ``image_shape`` after a
    crop): the preprocessor resizes each camera to at most ``FDPConfig.resize_shape`` (96x96 by
    default), so a 480x640 camera costs no more weights (3 x 96 x 96 x ``dim``) than a 96x96 one.
    """

    def __init__(self, features: dict[str, PolicyFeature], n_obs_steps: int, dim: int, image_shape=None):
        super().__init__()
        self.keys = list(features)
        self.embed = nn.ModuleDict()
        for key, feature in features.items():
            if feature.type is FeatureType.VISUAL:
                channels, height, width = feature.shape
                if image_shape is not None:
                    height, width = image_shape
                self.embed[module_key(key)] = nn.Conv2d(channels, dim, (height, width), stride=(height, width))
            else:
                self.embed[module_key(key)] = nn.Linear(feature.shape[0], dim)
        self.num_tokens = n_obs_steps * len(self.keys)
        self.pos_embed = nn.Parameter(torch.empty(1, self.num_tokens, dim))

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        tokens = []
        for key in self.keys:
            x = observations[key]  # (B, T, C, h, w) or (B, T, d)
            batch, steps = x.shape[:2]
            token = self.embed[module_key(key)](x.flatten(0, 1)).reshape(batch, steps, -1)  # (B, T, D)
            tokens.append(token)
        return torch.stack(tokens, dim=2).flatten(1, 2) + self.pos_embed  # (B, T, K, D) -> (B, T*K, D)


class ZeroConv(nn.Module):
    """Token-mixing 1x1 conv, zero-initialised: S observation tokens -> H action tokens. (B, S, D) -> (B, H, D)."""

    def __init__(self, num_tokens: int, horizon: int, dim: int):
        super().__init__()
        self.conv = zero_module(nn.Conv1d(num_tokens, horizon, kernel_size=1))

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)  # tokens as channels: (B, S, D) -> (B, H, D)


class ZeroLinear(nn.Module):
    """Dense map of the flattened sequence, zero-initialised. (B, S, D) -> (B, H, D)."""

    def __init__(self, num_tokens: int, horizon: int, dim: int):
        super().__init__()
        self.horizon = horizon
        self.linear = zero_module(nn.Linear(num_tokens * dim, horizon * dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(x.flatten(1)).unflatten(1, (self.horizon, -1))  # (B, S*D) -> (B, H*D) -> (B, H, D)


ZERO_LAYERS = {"conv": ZeroConv, "linear": ZeroLinear}


class BlockwiseResidual(nn.Module):
    """ViT residual conditioned on the noisy actions and the step through AdaLN.

    ``encode`` tokenises the observations once per action chunk; ``forward`` returns one
    (B, H, D) residual per block, to be added to the base DiT's block outputs.
    """

    def __init__(
        self,
        features: dict[str, PolicyFeature],
        n_obs_steps: int,
        horizon: int,
        action_dim: int,
        dim: int,
        n_layers: int,
        n_heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        zero_layer: str = "conv",
        image_shape: tuple[int, int] | None = None,
    ):
        super().__init__()
        self.tokenizer = ObservationTokenizer(features, n_obs_steps, dim, image_shape)
        self.time_embed = TimestepEncoder(dim)
        self.action_embed = nn.Linear(horizon * action_dim, dim)
        self.blocks = nn.ModuleList(DiTBlock(dim, n_heads, mlp_ratio, dropout) for _ in range(n_layers))
        zero_cls = ZERO_LAYERS[zero_layer]
        self.zero_layers = nn.ModuleList(
            zero_cls(self.tokenizer.num_tokens, horizon, dim) for _ in range(n_layers)
        )
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """Every layer's init: DiT's recipe for the tokenizer (patch embedding as a linear map),
        the embeddings and the blocks; zero layers (``zero_module``), so that an untrained residual
        leaves the base's prediction unchanged."""
        for embed in self.tokenizer.embed.values():
            init_linear_(embed)
        nn.init.normal_(self.tokenizer.pos_embed, std=0.02)
        init_timestep_encoder_(self.time_embed)
        init_linear_(self.action_embed)
        init_dit_blocks_(self.blocks)
        for zero_layer in self.zero_layers:
            zero_module(zero_layer)

    def encode(self, observations: dict[str, Tensor]) -> Tensor:
        """Observation tokens, once per action chunk. {key: (B, T, ...)} -> (B, S, D)."""
        return self.tokenizer(observations)

    def forward(self, x: Tensor, timesteps: Tensor, tokens: Tensor) -> list[Tensor]:
        c = self.time_embed(timesteps) + self.action_embed(x.flatten(1))  # (B, D) from (B,) and (B, H*A)
        residuals = []
        h = tokens  # (B, S, D)
        for block, zero_layer in zip(self.blocks, self.zero_layers, strict=True):
            h = block(h, c)  # (B, S, D)
            residuals.append(zero_layer(h))  # (B, H, D)
        return residuals
