"""How an FDP model composes its networks into one noise prediction: one small object per composition.

``make_composition(config)`` picks one, once. Each says what it adds to the base (``level``: the
network of one residual level), what the observations are encoded into once per chunk (``context``),
the composed prediction at one denoising step (``noise``), the AdaLN modulations it can compute for
every step at once (``modulations``), and the prediction its loss compares with the true noise
(``training_noise``). A composition holds no weights: the networks are the model's (``FDPModel``:
``base``, and ``residual_levels``, lowest first: a chained priority ``a>b>c`` has two levels).

- ``BaseOnly``: the base ``eps_theta(x_t, y^{1:k}, t)`` alone (DP-DiT when it reads every group).
- ``ClassifierFreeGuidance``: one network trained with the de-prioritised inputs dropped at random,
  sampled as ``(1 + w) eps(all) - w eps(prioritised)`` (the CFG baseline).
- ``OutputSum``: ``eps_theta + sum_l eps_phi_l`` (the paper's [b]; each level's final layer zero).
- ``PoCo``: ``eps_theta + w eps_phi``, the second policy trained on its own (the PoCo baseline).
- ``Blockwise``: every level's block outputs added to the base's blocks (the paper's [c]).

``weight`` (B, L) in ``noise``: each level's (CFG: the guidance term's) weight per sample, from
``--policy.residual_scale`` and the fallback to the levels below a failed input; None is weight 1.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from lerobot_fdp.nn.blockwise_residual import BlockwiseResidual
from lerobot_fdp.nn.conditional_dit import ConditionalDiT

# (the base's conditioning (B, D), the composition's own: per level (B, S, D) or (B, D); CFG's (B, D))
Context = tuple[Tensor, Any]


def per_step_modulations(dit, cond: Tensor, steps: Tensor) -> list[list[Tensor]]:
    """A DiT's AdaLN modulations for every sampling step at once (one matmul per layer reads its weights
    once per chunk): cond (N, D), steps (S,) -> S x [n_layers + 1 tensors of N rows]."""
    rows = cond.shape[0]
    modulations = dit.modulations(steps.repeat_interleave(rows), cond.repeat(len(steps), 1))  # (S*N, k) each
    return [list(step) for step in zip(*(m.split(rows) for m in modulations), strict=True)]


def _level_weights(weight: Tensor | None, levels: int, dtype: torch.dtype) -> list[Tensor | None]:
    """(B, L) -> L x (B,), or L x None."""
    return [None] * levels if weight is None else list(weight.T.to(dtype))


class Composition:
    """What every composition answers; its defaults are the base alone's."""

    droppable: tuple[str, ...] = ()  # the base's inputs that training drops at random (CFG)
    weighted_levels = 0  # how many terms ``weight`` scales (0: none, a base)
    reads_deprioritized = False  # whether a chunk reads the de-prioritised inputs (their failures matter)

    def level(self, features: dict, action_dim: int, config) -> nn.Module:
        raise TypeError(f"{type(self).__name__} has no residual levels.")

    def context(self, model, observations: dict[str, Tensor]) -> Context:
        return model.base.encode(observations), None

    def noise(self, model, x: Tensor, t: Tensor, context: Context, modulations: dict | None = None,
              weight: Tensor | None = None) -> Tensor:
        base_mod = modulations["base"] if modulations else None
        return model.base(x, t, context[0], modulations=base_mod)  # (B, H, A)

    def prioritised_noise(self, model, x: Tensor, t: Tensor, context: Context) -> Tensor:
        """``eps_theta`` on the prioritised inputs alone, along the same path (the diagnostics' base)."""
        return model.base(x, t, context[0])  # (B, H, A)

    def modulations(self, model, context: Context, steps: Tensor) -> list[dict]:
        """Per step ``{"base": ..., "residual": per level or None}``: those of the networks whose
        conditioning does not depend on the noisy actions."""
        return [{"base": b, "residual": None} for b in per_step_modulations(model.base.dit, context[0], steps)]

    def training_noise(self, model, x: Tensor, t: Tensor, observations: dict[str, Tensor],
                       uniforms: Tensor | None = None) -> Tensor:
        """The prediction the loss compares with the true noise. In the residual phase the frozen base
        has no trainable parameters, so the loss is ``||eps - eps_theta - eps_phi||^2``."""
        return self.noise(model, x, t, self.context(model, observations))


class BaseOnly(Composition):
    """The base alone: a base-phase policy, DP-DiT when it reads every group."""


class ClassifierFreeGuidance(Composition):
    """One network on every input, trained with the de-prioritised ones dropped (``cfg_drop_prob``),
    sampled with guidance weight ``cfg_weight`` away from the prioritised-only prediction."""

    weighted_levels = 1
    reads_deprioritized = True

    def __init__(self, config):
        self.config = config  # cfg_weight and cfg_drop_prob are read at each use (they may be overridden)
        self.droppable = tuple(config.resolved_priority.deprioritized)

    @property
    def guidance(self) -> float:
        return self.config.cfg_weight

    @property
    def drop_prob(self) -> float:
        return self.config.cfg_drop_prob

    def context(self, model, observations):
        full = model.base.encode(observations)
        batch = full.shape[0]
        drop_all = {key: torch.ones(batch, dtype=torch.bool, device=full.device) for key in self.droppable}
        return full, model.base.encode(observations, drop_all)

    def noise(self, model, x, t, context, modulations=None, weight=None):
        full_cond, prioritised_cond = context
        both = model.base(
            torch.cat([x, x]), torch.cat([t, t]), torch.cat([full_cond, prioritised_cond]),
            modulations=modulations["base"] if modulations else None,
        )  # (2B, H, A)
        full, prioritised = both.chunk(2)  # 2 x (B, H, A)
        if weight is not None:  # (B, 1) -> (B, H, A)
            return prioritised + weight.view(-1, 1, 1) * (1 + self.guidance) * (full - prioritised)
        return (1 + self.guidance) * full - self.guidance * prioritised  # (B, H, A)

    def prioritised_noise(self, model, x, t, context):
        return model.base(x, t, context[1])

    def modulations(self, model, context, steps):
        both = per_step_modulations(model.base.dit, torch.cat(context), steps)
        return [{"base": b, "residual": None} for b in both]

    def drop(self, batch: int, device: torch.device, uniforms: Tensor | None = None) -> dict[str, Tensor]:
        """Training's drop mask: one draw per sample, shared by every de-prioritised key, so a sample is
        conditioned on all inputs or, with probability ``drop_prob``, on the prioritised group alone
        (the two conditions sampling composes), never on part of the group. {key: (B,) bool}."""
        uniforms = torch.rand(batch, device=device) if uniforms is None else uniforms  # (B,)
        return dict.fromkeys(self.droppable, uniforms < self.drop_prob)

    def training_noise(self, model, x, t, observations, uniforms=None):
        return model.base(x, t, model.base.encode(observations, self.drop(x.shape[0], x.device, uniforms)))


class ResidualLevels(Composition):
    """What the residual compositions share: one network per level on top of the base, each encoding
    the observations once per chunk, each weighted per sample (``weight``)."""

    reads_deprioritized = True

    def __init__(self, levels: int):
        self.weighted_levels = levels

    def context(self, model, observations):
        return model.base.encode(observations), tuple(level.encode(observations) for level in model.residual_levels)


class OutputSum(ResidualLevels):
    """``eps_theta + scale * sum_l eps_phi_l``, each level a full-conditional DiT whose final layer
    starts at zero, so that the composition starts as the base."""

    scale = 1.0
    final_layer_init: str | None = "zero"

    def level(self, features, action_dim, config):
        final_layer_init = self.final_layer_init or config.final_layer_init
        return ConditionalDiT(features, action_dim, config, final_layer_init=final_layer_init)

    def noise(self, model, x, t, context, modulations=None, weight=None):
        base_cond, level_contexts = context
        base_mod, level_mods = (modulations["base"], modulations["residual"]) if modulations else (None, None)
        eps = model.base(x, t, base_cond, modulations=base_mod)  # (B, H, A)
        levels = zip(model.residual_levels, level_contexts, _level_weights(weight, len(level_contexts), x.dtype),
                     level_mods or [None] * len(level_contexts), strict=True)
        for level, level_context, level_weight, level_mod in levels:
            scale = self.scale if level_weight is None else self.scale * level_weight.view(-1, 1, 1)
            eps = eps + scale * level(x, t, level_context, modulations=level_mod)  # (B, H, A)
        return eps

    def modulations(self, model, context, steps):
        base_cond, level_contexts = context
        base = per_step_modulations(model.base.dit, base_cond, steps)
        levels = zip(model.residual_levels, level_contexts, strict=True)
        per_level = [per_step_modulations(level.dit, c, steps) for level, c in levels]
        return [{"base": b, "residual": list(r)} for b, r in zip(base, zip(*per_level, strict=True), strict=True)]


class PoCo(OutputSum):
    """``eps_theta + w eps_phi``: the second policy is an ordinary full-conditional DiT (its configured
    final layer) trained on its own, composed only at sampling (the PoCo baseline; one level)."""

    final_layer_init = None

    def __init__(self, config):
        super().__init__(levels=1)
        self.config = config  # poco_weight is read at each use (it may be overridden)

    @property
    def scale(self) -> float:
        return self.config.poco_weight

    def training_noise(self, model, x, t, observations, uniforms=None):
        return model.residual(x, t, model.residual.encode(observations))


class Blockwise(ResidualLevels):
    """The base's blocks each add the sum of the levels' block outputs (zero layers: the composition
    starts as the base). A level reads the noisy actions, so its modulations are computed each step."""

    def level(self, features, action_dim, config):
        return BlockwiseResidual(
            features,
            n_obs_steps=config.n_obs_steps,
            horizon=config.horizon,
            action_dim=action_dim,
            dim=config.dim_model,
            n_layers=config.n_layers,
            n_heads=config.n_heads,
            mlp_ratio=config.mlp_ratio,
            dropout=config.dropout,
            zero_layer=config.zero_layer,
            image_shape=config.crop_shape,
        )

    def noise(self, model, x, t, context, modulations=None, weight=None):
        base_cond, level_contexts = context
        block_residuals = None  # summed over the levels, lowest first: n_layers x (B, H, D)
        weights = _level_weights(weight, len(level_contexts), x.dtype)
        for level, level_context, level_weight in zip(model.residual_levels, level_contexts, weights, strict=True):
            outputs = level(x, t, level_context)  # n_layers x (B, H, D)
            if level_weight is not None:
                outputs = [level_weight.view(-1, 1, 1) * r for r in outputs]
            if block_residuals is not None:
                outputs = [below + r for below, r in zip(block_residuals, outputs, strict=True)]
            block_residuals = outputs
        base_mod = modulations["base"] if modulations else None
        return model.base(x, t, base_cond, block_residuals=block_residuals, modulations=base_mod)  # (B, H, A)


def make_composition(config) -> Composition:
    """The one place that reads ``phase`` and ``composition``."""
    if config.phase == "base":
        return BaseOnly()
    if config.phase == "cfg":
        return ClassifierFreeGuidance(config)
    if config.composition == "poco":
        return PoCo(config)
    return {"blockwise": Blockwise, "output": OutputSum}[config.composition](config.n_residual_levels)
