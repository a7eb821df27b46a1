"""FDPPolicy: Factorized Diffusion Policies as a LeRobot ``PreTrainedPolicy``.

Shapes: ``B`` batch, ``T = n_obs_steps``, ``H = horizon``, ``A`` action dim.
"""

from collections import deque
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Self

import torch
import torch.nn.functional as F  # noqa: N812
import torchvision.transforms.v2 as transforms
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.training_utils import EMAModel
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_fdp.nn.blockwise_residual import BlockwiseResidual
from lerobot_fdp.nn.conditional_dit import ConditionalDiT
from lerobot_fdp.policy.base_checkpoint import load_base, refuse_generic_fine_tuning
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.model_card import build_model_card
from lerobot_fdp.policy.validation import ValidationLoss, validation_draws, write_validation_loss


class FDPPolicy(PreTrainedPolicy):
    """Base DiT ``eps_theta(x_t, y^{1:k}, t)`` plus, in the residual phase, a residual
    ``eps_phi(x_t, y^{1:M}, t)`` trained over the frozen base; sampled by DDIM on their sum."""

    config_class = FDPConfig
    name = "fdp"

    def __init__(self, config: FDPConfig, **kwargs):
        """``kwargs``: what ``make_policy`` passes (``dataset_stats``, ``dataset_meta``); only read
        to refuse ``lerobot-train --policy.path=<residual checkpoint>`` (see
        ``base_checkpoint.refuse_generic_fine_tuning``)."""
        refuse_generic_fine_tuning(config, kwargs.get("dataset_stats"))
        super().__init__(config)
        config.validate_features()
        self.config = config
        self._ema: EMAModel | None = None
        self._ema_active = False
        self._validation = ValidationLoss()
        self._compiled_denoiser = None

        priority = config.resolved_priority
        features = config.input_features
        action_dim = config.action_feature.shape[0]
        self.input_keys = config.used_keys
        self.deprioritized_keys = priority.deprioritized  # parsed once, not per step
        self.base = ConditionalDiT(
            {key: features[key] for key in config.base_keys},
            action_dim,
            config,
            droppable=priority.deprioritized if config.phase == "cfg" else (),
        )
        self.residual = self._make_residual({key: features[key] for key in priority.all_keys}, action_dim)
        if config.phase == "residual":
            if config.base_path is not None:  # else a saved residual checkpoint: the base is in its weights
                load_base(self)
            self.base.requires_grad_(False)
            self.base.eval()

        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            prediction_type="epsilon",
        )
        self.sampler = DDIMScheduler.from_config(self.noise_scheduler.config)
        self.sampler.set_timesteps(config.num_inference_steps)
        if config.crop_shape is not None:
            self._train_crop = transforms.RandomCrop(config.crop_shape)
            self._eval_crop = transforms.CenterCrop(config.crop_shape)
        self.reset()

    # --- construction -----------------------------------------------------------------------

    def _make_residual(self, features, action_dim: int):
        config = self.config
        if config.phase != "residual":
            return None
        if config.composition == "blockwise":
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
        # "output" starts at zero so that the composition starts as the base; "poco" is an
        # ordinary full-conditional DiT trained on its own.
        final_init = "zero" if config.composition == "output" else config.final_layer_init
        return ConditionalDiT(features, action_dim, config, final_layer_init=final_init)

    # --- LeRobot policy API -----------------------------------------------------------------

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return self._trainable_parameters()

    def reset(self) -> None:
        """Clear the observation and action queues; call on ``env.reset()``."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self.input_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, None]:
        """Denoising loss on a batch with actions (B, H, A) and observations (B, T, ...)."""
        observations = self._observations(batch)
        actions = batch[ACTION]
        _check_finite({ACTION: actions})
        if self.training:
            noise = torch.randn_like(actions)
            timesteps = torch.randint(
                0, self.config.num_train_timesteps, (actions.shape[0],), device=actions.device
            )
        else:  # lerobot-train's held-out evaluation (--dataset.eval_split): the same draws every round
            noise, timesteps = validation_draws(actions, self.config.num_train_timesteps, self._validation.batches)
        noisy_actions = self.noise_scheduler.add_noise(actions, noise, timesteps)
        with self._autocast():
            predicted = self._training_noise(noisy_actions, timesteps, observations)
        loss = F.mse_loss(predicted.float(), noise, reduction="none").mean(dim=(1, 2))
        if not self.training:
            self._validation.add(loss.mean())
        return (loss.mean() if reduction == "mean" else loss), None

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The ``n_action_steps`` actions to execute: (B, n_action_steps, A).

        Uses the queued observation history after ``select_action``, else ``batch`` directly.
        """
        if any(len(self._queues[key]) for key in self.input_keys):
            batch = {key: torch.stack(list(self._queues[key]), dim=1) for key in self.input_keys}
        observations = self._observations(batch)
        actions = self._sample(observations, noise)
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, A) per call; a new chunk is sampled every ``n_action_steps`` calls."""
        batch = {key: value for key, value in batch.items() if key != ACTION}
        self._queues = populate_queues(self._queues, batch)
        if not self._queues[ACTION]:
            self._queues[ACTION].extend(self.predict_action_chunk(batch, noise=noise).transpose(0, 1))
        return self._queues[ACTION].popleft()

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step: advance the EMA of the weights."""
        if not self.config.use_ema:
            return
        parameters = self._trainable_parameters()
        if self._ema is None:
            self._ema = EMAModel(
                parameters, decay=self.config.ema_decay, use_ema_warmup=True, power=self.config.ema_power
            )
        else:
            self._ema.step(parameters)

    def train(self, mode: bool = True) -> Self:
        """Eval mode swaps the EMA weights in; train mode swaps the trained ones back. The
        frozen base always stays in eval mode."""
        super().train(mode)
        if self.config.phase == "residual":
            self.base.eval()
        self._set_ema_weights(not mode)
        if mode:
            self._validation.close_round()
        return self

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        with self._ema_weights():
            super()._save_pretrained(save_directory, state_dict=state_dict)
        if self._validation.last is not None:
            write_validation_loss(save_directory, self._validation.last)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        return build_model_card(self.config, dataset_repo_id, license=license, tags=tags)

    # --- noise prediction -------------------------------------------------------------------

    def _context(self, observations: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Observation encodings, computed once per chunk: (base conditioning, residual context)."""
        base_cond = self.base.encode(observations)
        if self.config.phase == "cfg":
            batch = base_cond.shape[0]
            drop_all = {
                key: torch.ones(batch, dtype=torch.bool, device=base_cond.device)
                for key in self.deprioritized_keys
            }
            return base_cond, self.base.encode(observations, drop_all)
        residual_context = None if self.residual is None else self.residual.encode(observations)
        return base_cond, residual_context

    def _predicted_noise(self, x: Tensor, timesteps: Tensor, context, modulations: dict | None = None) -> Tensor:
        """The sampling rule of each method. (B, H, A) -> (B, H, A). ``modulations``: this step's
        precomputed AdaLN modulations (``_step_modulations``), else they are computed here."""
        config = self.config
        base_cond, other = context  # (B, D); residual context (B, S, D) or (B, D), cfg's (B, D)
        base_mod, residual_mod = (modulations["base"], modulations["residual"]) if modulations else (None, None)
        if config.phase == "base":
            return self.base(x, timesteps, base_cond, modulations=base_mod)  # (B, H, A)
        if config.phase == "cfg":
            both = self.base(
                torch.cat([x, x]), torch.cat([timesteps, timesteps]), torch.cat([base_cond, other]), modulations=base_mod
            )  # (2B, H, A)
            full, prioritized = both.chunk(2)  # 2 x (B, H, A)
            return (1 + config.cfg_weight) * full - config.cfg_weight * prioritized  # (B, H, A)
        if config.composition == "blockwise":
            block_residuals = self.residual(x, timesteps, other)  # n_layers x (B, H, D)
            return self.base(x, timesteps, base_cond, block_residuals=block_residuals, modulations=base_mod)  # (B, H, A)
        weight = config.poco_weight if config.composition == "poco" else 1.0
        eps_base = self.base(x, timesteps, base_cond, modulations=base_mod)  # (B, H, A)
        return eps_base + weight * self.residual(x, timesteps, other, modulations=residual_mod)  # (B, H, A)

    def _training_noise(self, x: Tensor, timesteps: Tensor, observations: dict[str, Tensor]) -> Tensor:
        """The prediction the loss compares with the true noise. The frozen base has no trainable
        parameters, so in the residual phase the loss is ``||eps - eps_theta - eps_phi||^2``."""
        config = self.config
        if config.phase == "cfg":
            return self.base(x, timesteps, self.base.encode(observations, self._cfg_drop(x.shape[0], x.device)))
        if config.phase == "residual" and config.composition == "poco":
            return self.residual(x, timesteps, self.residual.encode(observations))
        return self._predicted_noise(x, timesteps, self._context(observations))

    def _cfg_drop(self, batch: int, device: torch.device) -> dict[str, Tensor]:
        """CFG training's drop mask: one draw per sample, shared by every de-prioritised key, so a
        sample is conditioned on all modalities or, with probability ``cfg_drop_prob``, on the
        prioritised group alone (the two conditions sampling composes), never on part of the group.
        {key: (B,) bool}."""
        dropped = torch.rand(batch, device=device) < self.config.cfg_drop_prob  # (B,)
        return dict.fromkeys(self.deprioritized_keys, dropped)

    def _sample(self, observations: dict[str, Tensor], noise: Tensor | None) -> Tensor:
        """DDIM over the composed noise prediction. Returns the whole chunk (B, H, A).

        Everything fixed within a chunk is computed once: the observation encodings and the AdaLN
        modulations of the networks whose conditioning does not depend on the noisy actions, for
        all DDIM steps in one batch. The chunk itself stays float32; the networks run in ``dtype``.
        """
        with self._autocast():
            context = self._context(observations)
            step_modulations = self._step_modulations(context)
        batch = context[0].shape[0]
        shape = (batch, self.config.horizon, self.config.action_feature.shape[0])
        x = noise if noise is not None else torch.randn(shape, device=context[0].device)
        denoise = self._denoiser()
        for t, modulations in zip(self.sampler.timesteps, step_modulations, strict=True):
            timesteps = torch.full((batch,), int(t), dtype=torch.long, device=x.device)
            with self._autocast():
                eps = denoise(x, timesteps, context, modulations)  # (B, H, A)
            x = self.sampler.step(eps.float(), t, x).prev_sample  # (B, H, A), float32
        return x

    def _step_modulations(self, context) -> list[dict[str, list[Tensor] | None]]:
        """Per DDIM step, the AdaLN modulations of the base (and of an output/PoCo residual, whose
        conditioning is fixed too), computed for every step at once: one matmul per layer reads its
        weights once per chunk. The block-wise residual is conditioned on the noisy actions, so its
        modulations are computed at each step."""
        config = self.config
        base_cond, other = context
        steps = self.sampler.timesteps.to(base_cond.device)  # (S,)

        def per_step(dit, cond: Tensor) -> list[list[Tensor]]:  # cond (N, D) -> S x [n_layers + 1 tensors]
            rows = cond.shape[0]
            modulations = dit.modulations(steps.repeat_interleave(rows), cond.repeat(len(steps), 1))  # (S*N, k) each
            return [list(step) for step in zip(*(m.split(rows) for m in modulations), strict=True)]

        base = per_step(self.base.dit, torch.cat([base_cond, other]) if config.phase == "cfg" else base_cond)
        residual = [None] * len(steps)
        if config.phase == "residual" and config.composition != "blockwise":
            residual = per_step(self.residual.dit, other)
        return [{"base": b, "residual": r} for b, r in zip(base, residual, strict=True)]

    def _denoiser(self):
        """``_predicted_noise``, compiled once with ``torch.compile`` when ``compile_model`` is set
        (CUDA graphs on a GPU)."""
        if not self.config.compile_model:
            return self._predicted_noise
        if self._compiled_denoiser is None:
            mode = "reduce-overhead" if self.config.device.startswith("cuda") else None
            self._compiled_denoiser = torch.compile(self._predicted_noise, mode=mode, dynamic=False)
        return self._compiled_denoiser

    def _autocast(self):
        """Mixed precision in ``config.dtype`` (a no-op for float32). Inside lerobot-train, accelerate's
        autocast for the same dtype is already active and this nests as a no-op."""
        if self.config.dtype == "float32":
            return nullcontext()
        device_type = next(self.parameters()).device.type
        return torch.autocast(device_type, dtype=self.config.torch_dtype)

    # --- inputs -----------------------------------------------------------------------------

    def _observations(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The inputs this policy uses, checked and shaped (B, T, *feature shape); images cropped."""
        observations = {}
        for key in self.input_keys:
            if key not in batch:
                raise KeyError(f"Observation '{key}' is missing; this FDP policy reads {list(self.input_keys)}.")
            x = batch[key]
            expected = tuple(self.config.input_features[key].shape)
            if tuple(x.shape[-len(expected) :]) != expected or x.ndim not in (len(expected) + 1, len(expected) + 2):
                raise ValueError(
                    f"Observation '{key}' has shape {tuple(x.shape)}; expected (B, {self.config.n_obs_steps}, "
                    f"{', '.join(map(str, expected))}) or (B, {', '.join(map(str, expected))})."
                )
            if x.ndim == len(expected) + 1:
                x = x.unsqueeze(1).expand(-1, self.config.n_obs_steps, *expected)
            if x.shape[1] != self.config.n_obs_steps:
                raise ValueError(
                    f"Observation '{key}' holds {x.shape[1]} steps; n_obs_steps={self.config.n_obs_steps}."
                )
            observations[key] = x
        _check_finite(observations)
        if self.config.crop_shape is not None:
            crop = self._train_crop if self.training else self._eval_crop
            for key in self.config.image_features:
                if key in observations:
                    x = observations[key]
                    observations[key] = crop(x.flatten(0, 1)).unflatten(0, x.shape[:2])
        return observations

    # --- EMA --------------------------------------------------------------------------------

    def _trainable_parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def _set_ema_weights(self, active: bool) -> None:
        if self._ema is None or active == self._ema_active:
            return
        parameters = self._trainable_parameters()
        if active:
            self._ema.store(parameters)
            self._ema.copy_to(parameters)
        else:
            self._ema.restore(parameters)
        self._ema_active = active

    @contextmanager
    def _ema_weights(self):
        was_active = self._ema_active
        self._set_ema_weights(True)
        try:
            yield
        finally:
            self._set_ema_weights(was_active)


def _check_finite(tensors: dict[str, Tensor]) -> None:
    """Raise naming the first key holding NaN or inf (one device sync for all keys)."""
    flags = torch.stack([torch.isfinite(x).all() for x in tensors.values()])
    if not bool(flags.all()):
        bad = next(key for key, ok in zip(tensors, flags.tolist(), strict=True) if not ok)
        raise ValueError(f"'{bad}' contains NaN or inf values.")
