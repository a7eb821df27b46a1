"""Configuration of the FDP policy (``--policy.type=fdp``) and its baselines."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

from lerobot_fdp.policy.priority import ModalityPriority, parse_priority

PHASES = ("base", "residual", "cfg")
COMPOSITIONS = ("blockwise", "output", "poco")
ZERO_LAYERS = ("conv", "linear")

# Fields that define the frozen base network; a residual-phase config adopts them from the base.
BASE_DEFINED_FIELDS = (
    "n_obs_steps",
    "horizon",
    "dim_model",
    "n_layers",
    "n_heads",
    "mlp_ratio",
    "dropout",
    "lowdim_hidden_dim",
    "lowdim_embed_dim",
    "crop_shape",
    "final_layer_init",
    "num_train_timesteps",
    "beta_schedule",
    "beta_start",
    "beta_end",
    "clip_sample",
    "clip_sample_range",
)


@PreTrainedConfig.register_subclass("fdp")
@dataclass
class FDPConfig(PreTrainedConfig):
    """Factorized Diffusion Policy.

    Phases (``phase``):
      - ``base``: a DiT conditioned on the prioritised group of ``priority`` only. With a single
        group it conditions on every modality jointly: the DP-DiT baseline.
      - ``residual``: loads the base from ``base_path``, freezes it and trains a residual on all
        modalities with ``||eps - eps_theta(y^{1:k}) - eps_phi(y^{1:M})||^2``; sampling uses
        ``eps_theta + eps_phi``. ``composition`` picks how the two are joined:
        ``blockwise`` (paper Fig. [c], ViT residual added to the base's blocks through zero layers),
        ``output`` (Fig. [b], a second DiT whose output is added) or ``poco`` (a second DiT trained
        independently on all modalities, sampled with ``eps_theta + poco_weight * eps_phi``).
        If ``base_path`` is itself a residual-phase checkpoint, its residual is fine-tuned
        (few-shot adaptation) and its normalisation is kept.
      - ``cfg``: classifier-free guidance baseline: one DiT on all modalities with the
        de-prioritised group dropped with probability ``cfg_drop_prob`` during training, sampled
        with ``(1 + w) eps(y^{1:M}) - w eps(y^{1:k})``, ``w = cfg_weight``.
    """

    # Inputs / outputs structure.
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Factorisation.
    priority: str = "prop>*"
    phase: str = "base"
    composition: str = "blockwise"
    zero_layer: str = "conv"
    base_path: str | None = None
    # Set once the base's weights live inside this policy (a saved residual checkpoint): the
    # checkpoint then no longer needs ``base_path`` to exist. Records where the base came from.
    base_source: str | None = None
    # "last": base_path is the checkpoint to use; "validation": base_path is a base run whose
    # checkpoints were validated (--dataset.eval_split, --eval_steps) and the best one is taken.
    base_selection: str = "last"
    poco_weight: float = 0.1
    cfg_drop_prob: float = 0.2
    cfg_weight: float = 0.1

    # DiT backbone (defaults: the paper's DiT-S).
    dim_model: int = 384
    n_layers: int = 12
    n_heads: int = 6
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    # "gaussian" (the paper's choice for the final AdaLN layer) or "zero" (original DiT).
    final_layer_init: str = "gaussian"

    # Observation encoders: one untrained ResNet-18 per camera, one MLP per vector feature.
    lowdim_hidden_dim: int = 256
    lowdim_embed_dim: int = 64
    crop_shape: tuple[int, int] | None = None

    # Noise schedule: DDPM for training, DDIM for sampling (diffusers).
    num_train_timesteps: int = 100
    num_inference_steps: int = 8
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    clip_sample: bool = True
    clip_sample_range: float = 1.0

    # Exponential moving average of the trained weights, used for evaluation and saving.
    use_ema: bool = True
    ema_decay: float = 0.9999
    ema_power: float = 0.75

    # Optimisation (paper: lr 1e-4, weight decay 1e-3).
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500

    def __post_init__(self):
        super().__post_init__()
        _check_choice("phase", self.phase, PHASES)
        _check_choice("composition", self.composition, COMPOSITIONS)
        _check_choice("zero_layer", self.zero_layer, ZERO_LAYERS)
        _check_choice("final_layer_init", self.final_layer_init, ("gaussian", "zero"))
        _check_choice("base_selection", self.base_selection, ("last", "validation"))
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps={self.n_action_steps} must be <= horizon - n_obs_steps + 1 "
                f"= {self.horizon - self.n_obs_steps + 1}."
            )
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model={self.dim_model} must be divisible by n_heads={self.n_heads}.")
        if not 0.0 <= self.cfg_drop_prob < 1.0:
            raise ValueError(f"cfg_drop_prob={self.cfg_drop_prob} must be in [0, 1).")
        if self.phase == "residual" and not self.base_path and not self._base_embedded:
            raise ValueError("phase=residual needs --policy.base_path=<base checkpoint dir or hub id>.")
        if self.phase == "residual" and self.base_path and not self._base_embedded:
            if self.base_selection == "validation":
                from lerobot_fdp.policy.validation import best_checkpoint

                self.base_path, self.base_selection = str(best_checkpoint(self.base_path)), "last"
            self._adopt_base_architecture()

    # --- derived ----------------------------------------------------------------------------

    @property
    def _base_embedded(self) -> bool:
        """True for a saved residual checkpoint, whose weights already hold the base."""
        return self.base_path is None and self.base_source is not None

    @property
    def resolved_priority(self) -> ModalityPriority:
        return parse_priority(self.priority, self.input_features or {})

    @property
    def base_keys(self) -> tuple[str, ...]:
        """Input keys of the base (cfg: of the one model, all modalities)."""
        priority = self.resolved_priority
        return priority.all_keys if self.phase == "cfg" else priority.prioritized

    @property
    def used_keys(self) -> tuple[str, ...]:
        """Input keys the policy reads (and a checkpoint of it holds weights and statistics for):
        the prioritised group for a base, every group otherwise."""
        priority = self.resolved_priority
        return priority.prioritized if self.phase == "base" else priority.all_keys

    # --- LeRobot contract -------------------------------------------------------------------

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def drop_n_last_frames(self) -> int:
        """Frames at each episode's end that lerobot-train's sampler skips (mostly padded chunks)."""
        return self.horizon - self.n_action_steps - self.n_obs_steps + 1

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        """Resolve the priority against the features; raises before any training step."""
        if self.action_feature is None:
            raise ValueError("FDP needs an 'action' output feature.")
        priority = self.resolved_priority
        if self.phase != "base" and len(priority.groups) < 2:
            raise ValueError(
                f"phase={self.phase} needs two priority groups (e.g. 'prop>vision'); got '{self.priority}'."
            )
        for key in priority.all_keys:
            shape = tuple(self.input_features[key].shape)
            if key in self.image_features and self.crop_shape is not None:
                if any(c > s for c, s in zip(self.crop_shape, shape[1:], strict=True)):
                    raise ValueError(f"crop_shape={self.crop_shape} is larger than '{key}' of shape {shape}.")

    # --- residual phase ---------------------------------------------------------------------

    def _adopt_base_architecture(self) -> None:
        """Copy the base-defining fields from the base checkpoint's config."""
        from lerobot_fdp.policy.base_checkpoint import load_fdp_config

        base = load_fdp_config(self.base_path)
        defaults = {f.name: f.default for f in fields(FDPConfig) if f.name in BASE_DEFINED_FIELDS}
        for name in BASE_DEFINED_FIELDS:
            ours, theirs = getattr(self, name), getattr(base, name)
            if _normalise(ours) == _normalise(theirs):
                continue
            if _normalise(ours) != _normalise(defaults[name]):
                raise ValueError(
                    f"--policy.{name}={ours} conflicts with the base checkpoint '{self.base_path}' "
                    f"({name}={theirs}); the frozen base defines it, so drop the flag."
                )
            logging.info("FDP residual phase: %s=%s taken from the base checkpoint.", name, theirs)
            setattr(self, name, theirs)


def _normalise(value):
    return list(value) if isinstance(value, tuple) else value


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"--policy.{name}='{value}' is not one of {', '.join(choices)}.")
