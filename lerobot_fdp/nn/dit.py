"""DiT building blocks with AdaLN-Zero conditioning (Peebles & Xie, 2023), for 1-D token sequences.

Shapes: ``B`` batch, ``S`` tokens, ``D`` model width, ``H`` action horizon, ``A`` action dim,
``C`` observation-encoding width.

The blocks hold no initialisation of their own: each network that owns blocks (``ActionDiT`` here,
``BlockwiseResidual``) sets every layer's init in one ``initialize_weights`` method, as DiT does.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import Tensor, nn


def zero_module(module: nn.Module) -> nn.Module:
    """Set every parameter of ``module`` to zero and return it (ControlNet's zero layers, AdaLN-Zero)."""
    for parameter in module.parameters():
        nn.init.zeros_(parameter)
    return module


def init_linear_(layer: nn.Linear | nn.Conv1d | nn.Conv2d) -> None:
    """DiT's init for a dense map: Xavier-uniform weight (a conv as the linear map of its flattened
    input), zero bias."""
    nn.init.xavier_uniform_(layer.weight.view(layer.weight.shape[0], -1))
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)


def init_dit_blocks_(blocks: nn.ModuleList) -> None:
    """DiT's init for a stack of ``DiTBlock``: Xavier attention and MLP, zero AdaLN modulation (so a
    fresh block is the identity)."""
    for block in blocks:
        for layer in (block.attn.qkv, block.attn.proj, block.mlp[0], block.mlp[-1]):
            init_linear_(layer)
        zero_module(block.modulation[-1])


def init_timestep_encoder_(encoder: TimestepEncoder) -> None:
    """DiT's init for the timestep MLP: normal(0, 0.02) weights, zero biases."""
    for layer in (encoder.mlp.linear_1, encoder.mlp.linear_2):
        nn.init.normal_(layer.weight, std=0.02)
        nn.init.zeros_(layer.bias)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """``x * (1 + scale) + shift`` with (B, D) modulations broadcast over tokens of x (B, S, D)."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class TimestepEncoder(nn.Module):
    """Diffusion step -> embedding: sinusoidal features then an MLP (diffusers). (B,) -> (B, D)."""

    def __init__(self, dim: int):
        super().__init__()
        self.sinusoid = Timesteps(dim, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.mlp = TimestepEmbedding(dim, dim)

    def forward(self, timesteps: Tensor) -> Tensor:
        features = self.sinusoid(timesteps)  # (B, D), float32
        return self.mlp(features.to(self.mlp.linear_1.weight.dtype))  # (B, D)


class SelfAttention(nn.Module):
    """Multi-head self-attention on ``scaled_dot_product_attention``. (B, S, D) -> (B, S, D)."""

    def __init__(self, dim: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        q, k, v = self.qkv(x).unflatten(-1, (3, self.n_heads, -1)).permute(2, 0, 3, 1, 4)  # 3 x (B, h, S, D/h)
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)  # (B, h, S, D/h)
        return self.proj(out.transpose(1, 2).flatten(2))  # (B, S, D)


class DiTBlock(nn.Module):
    """Self-attention + MLP, both modulated and gated by the conditioning. (B, S, D), (B, D) -> (B, S, D).

    ``modulation(c)`` (B, 6D) may be computed ahead (for every DDIM step at once) and passed to
    ``forward`` as ``modulation=``.
    """

    def __init__(self, dim: int, n_heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(dim, n_heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(hidden, dim)
        )
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x: Tensor, c: Tensor | None = None, modulation: Tensor | None = None) -> Tensor:
        modulation = self.modulation(c) if modulation is None else modulation  # (B, 6D)
        shift_attn, scale_attn, gate_attn, shift_mlp, scale_mlp, gate_mlp = modulation.chunk(6, dim=-1)  # 6 x (B, D)
        h = modulate(self.norm1(x), shift_attn, scale_attn)  # (B, S, D)
        x = x + gate_attn.unsqueeze(1) * self.attn(h)  # (B, S, D)
        h = modulate(self.norm2(x), shift_mlp, scale_mlp)  # (B, S, D)
        return x + gate_mlp.unsqueeze(1) * self.mlp(h)  # (B, S, D)


class FinalLayer(nn.Module):
    """Modulated LayerNorm then a projection to the output width. (B, S, D), (B, D) -> (B, S, out)."""

    def __init__(self, dim: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.linear = nn.Linear(dim, out_dim)

    def forward(self, x: Tensor, c: Tensor | None = None, modulation: Tensor | None = None) -> Tensor:
        modulation = self.modulation(c) if modulation is None else modulation  # (B, 2D)
        shift, scale = modulation.chunk(2, dim=-1)  # 2 x (B, D)
        return self.linear(modulate(self.norm(x), shift, scale))  # (B, S, out)


class ActionDiT(nn.Module):
    """Noise predictor over an action chunk: ``eps(x_t, t, cond)``. (B, H, A), (B,), (B, D) -> (B, H, A).

    Tokens are the H noisy actions; the conditioning ``c = emb(t) + W y`` drives every block's
    AdaLN, where ``cond = W y = embed_condition(y)`` is computed once per action chunk.
    ``block_residuals`` (one (B, H, D) tensor per block) are added to the block outputs: the hook
    for FDP's block-wise composition.

    ``modulations(timesteps, cond)`` is every AdaLN modulation for given steps; sampling computes
    them for all DDIM steps of a chunk in one batch and passes each step's to ``forward``, so the
    modulation weights (a quarter of the network) are read once per chunk, not once per step:
    at batch 1 on a CPU, sampling is bound by reading weights from memory.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        cond_dim: int,
        dim: int,
        n_layers: int,
        n_heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        final_layer_init: str = "gaussian",
    ):
        super().__init__()
        self.action_embed = nn.Linear(action_dim, dim)
        self.pos_embed = nn.Parameter(torch.empty(1, horizon, dim))
        self.time_embed = TimestepEncoder(dim)
        self.cond_embed = nn.Linear(cond_dim, dim)
        self.blocks = nn.ModuleList(DiTBlock(dim, n_heads, mlp_ratio, dropout) for _ in range(n_layers))
        self.final = FinalLayer(dim, action_dim)
        self.initialize_weights(final_layer_init)

    def initialize_weights(self, final_layer_init: str) -> None:
        """Every layer's init (DiT's recipe; the final layer as ``final_layer_init`` says)."""
        init_linear_(self.action_embed)
        init_linear_(self.cond_embed)
        nn.init.normal_(self.pos_embed, std=0.02)
        init_timestep_encoder_(self.time_embed)
        init_dit_blocks_(self.blocks)
        for layer in (self.final.modulation[-1], self.final.linear):
            if final_layer_init == "gaussian":  # the paper's choice: slightly better than DiT's zeros
                nn.init.normal_(layer.weight, std=0.02)
                nn.init.zeros_(layer.bias)
            else:
                zero_module(layer)

    def embed_condition(self, observations: Tensor) -> Tensor:
        """Observation encoding (B, C) -> its share of the AdaLN conditioning (B, D)."""
        return self.cond_embed(observations)

    def modulations(self, timesteps: Tensor, cond: Tensor) -> list[Tensor]:
        """AdaLN modulations of every block and the final layer: (N,), (N, D) -> n_layers x (N, 6D) + [(N, 2D)]."""
        c = self.time_embed(timesteps) + cond  # (N, D)
        return [block.modulation(c) for block in self.blocks] + [self.final.modulation(c)]

    def forward(
        self,
        x: Tensor,
        timesteps: Tensor,
        cond: Tensor,
        block_residuals: list[Tensor] | None = None,
        modulations: list[Tensor] | None = None,
    ) -> Tensor:
        if modulations is None:
            modulations = self.modulations(timesteps, cond)  # n_layers x (B, 6D) + [(B, 2D)]
        h = self.action_embed(x) + self.pos_embed  # (B, H, D)
        for index, block in enumerate(self.blocks):
            h = block(h, modulation=modulations[index])  # (B, H, D)
            if block_residuals is not None:
                h = h + block_residuals[index]  # (B, H, D)
        return self.final(h, modulation=modulations[-1])  # (B, H, A)
