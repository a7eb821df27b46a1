"""A DiT noise predictor conditioned on a set of observation features (DP-DiT, FDP's base, the
output composition's residual, PoCo's second model).

Its parts initialise themselves (``ObservationEncoder.initialize_weights``, ``ActionDiT.initialize_weights``).
"""

from __future__ import annotations

from lerobot.configs.types import PolicyFeature
from torch import Tensor, nn

from lerobot_fdp.nn.dit import ActionDiT
from lerobot_fdp.nn.encoders import ObservationEncoder


class ConditionalDiT(nn.Module):
    """``eps(x_t, y, t)``: ``encode`` maps observations to a conditioning vector (B, D), once per
    chunk; ``forward`` predicts the noise. (B, H, A), (B,), (B, D) -> (B, H, A)."""

    def __init__(
        self,
        features: dict[str, PolicyFeature],
        action_dim: int,
        config,
        droppable: tuple[str, ...] = (),
        final_layer_init: str | None = None,
    ):
        super().__init__()
        self.encoder = ObservationEncoder(
            features, config.n_obs_steps, config.lowdim_hidden_dim, config.lowdim_embed_dim, droppable
        )
        self.dit = ActionDiT(
            action_dim=action_dim,
            horizon=config.horizon,
            cond_dim=self.encoder.out_dim,
            dim=config.dim_model,
            n_layers=config.n_layers,
            n_heads=config.n_heads,
            mlp_ratio=config.mlp_ratio,
            dropout=config.dropout,
            final_layer_init=final_layer_init or config.final_layer_init,
        )

    def encode(self, observations: dict[str, Tensor], drop: dict[str, Tensor] | None = None) -> Tensor:
        """{key: (B, T, ...)} -> (B, C) -> (B, D)."""
        return self.dit.embed_condition(self.encoder(observations, drop))

    def forward(self, x: Tensor, timesteps: Tensor, cond: Tensor, **dit_options) -> Tensor:
        """``ActionDiT.forward`` (``block_residuals=``, ``modulations=``). (B, H, A), (B,), (B, D) -> (B, H, A)."""
        return self.dit(x, timesteps, cond, **dit_options)  # (B, H, A)
