"""FDPPolicy: Factorized Diffusion Policies as a LeRobot ``PreTrainedPolicy``.

Shapes: ``B`` batch, ``T = n_obs_steps``, ``H = horizon``, ``A`` action dim.

Training state beyond LeRobot's (``fdp_training_state.safetensors`` next to ``model.safetensors``,
which holds the EMA weights for inference): the trained (raw) weights and the EMA shadow of the
trainable parameters, the EMA's step, the count of training steps and the seed of the training
draws. ``lerobot-train --resume=true`` restores it, so a resumed run continues exactly. Training
draws (noise, timestep, CFG drop; the image crop) are keyed by ``(seed, step, frame index)``, not
drawn from the global RNG (``draws.py``), so they do not depend on how many processes share a batch
or on the draws LeRobot's data loader makes when a run resumes.
"""

import logging
from collections import deque
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Self

import torch
import torch.nn.functional as F  # noqa: N812
import torchvision.transforms.v2 as transforms
from diffusers import DDPMScheduler
from diffusers.training_utils import EMAModel
from lerobot.configs import parser
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from lerobot_fdp.nn.blockwise_residual import BlockwiseResidual
from lerobot_fdp.nn.conditional_dit import ConditionalDiT
from lerobot_fdp.policy.base_checkpoint import load_base, refuse_generic_fine_tuning
from lerobot_fdp.policy.chunk_inpainting import ChunkPrefix, chunk_prefix
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.draws import crop_generator, frame_keys, training_draws, validation_draws
from lerobot_fdp.policy.input_health import ConstantFrames, InputMonitor
from lerobot_fdp.policy.lerobot_api import check_train_flags, save_lerobot_weights, whole_state, writes_files
from lerobot_fdp.policy.model_card import build_model_card
from lerobot_fdp.policy.process_group import hold_default_process_group
from lerobot_fdp.policy.quantization import Int8Inference
from lerobot_fdp.policy.samplers import make_sampler
from lerobot_fdp.policy.validation import ValidationLoss, check_validation_schedule, write_validation

TRAINING_STATE_FILE = "fdp_training_state.safetensors"
TRAINING_STATE_FORMAT = "1"


class FDPPolicy(PreTrainedPolicy):
    """Base DiT ``eps_theta(x_t, y^{1:k}, t)`` plus, in the residual phase, a residual
    ``eps_phi(x_t, y^{1:M}, t)`` trained over the frozen base; sampled on their sum (DDIM by default,
    ``--policy.sampler``).

    With a chained priority (``a>b>c``) the residual phase holds one residual per group after the
    first: ``frozen_residuals`` (levels 1 .. n-2, each on the groups up to its own, trained by
    earlier runs) and ``residual``, the level this run trains on every group; the prediction is the
    base's plus every level's (block-wise: every level's block outputs added to the base's blocks)."""

    config_class = FDPConfig
    name = "fdp"

    def __init__(self, config: FDPConfig, **kwargs):
        """``kwargs``: what ``make_policy`` passes (``dataset_stats``, ``dataset_meta``); only read
        to refuse ``lerobot-train --policy.path=<residual checkpoint>`` (see
        ``base_checkpoint.refuse_generic_fine_tuning``)."""
        refuse_generic_fine_tuning(config, kwargs.get("dataset_stats"))
        if kwargs.get("dataset_stats") is not None:  # a lerobot-train run: refuse before its first step
            check_validation_schedule(*_train_schedule())
            check_train_flags()  # LeRobot's --ema.enable, sharding, gradient accumulation (after 0.6.1)
        super().__init__(config)
        config.validate_features()
        self.config = config
        self._ema: EMAModel | None = None
        self._ema_active = False
        self._validation = ValidationLoss()
        self._compiled_denoiser = None
        self._train_steps = 0  # training-mode forward calls: the step that keys the training draws
        # The seed of the training draws: the process's torch seed (lerobot-train's --seed, the same on
        # every process), read without consuming the global RNG.
        self._draw_seed = torch.initial_seed()
        self._saving_for_hub = False

        priority = self._priority = config.resolved_priority
        features = config.input_features
        action_dim = config.action_feature.shape[0]
        self.input_keys = config.used_keys
        self.deprioritized_keys = priority.deprioritized  # parsed once, not per step
        # Failed de-prioritised inputs at inference (on_deprioritized_failure); a base reads none.
        self._monitor = InputMonitor(
            self.deprioritized_keys if config.phase != "base" else (),
            config.image_features,
            config.frozen_input_steps,
            fallback="the levels below the failed input's group" if config.n_residual_levels > 1 else "the base alone",
            constant_check=config.constant_input_check,
        )
        # What the de-prioritised cameras showed in training: a constant frame like those is not a failure.
        self.constant_frames = ConstantFrames(
            {key: self._input_shape(key) for key in self._monitor.image_keys}
        )
        self._monitor.constant_frames = self.constant_frames
        self.base = ConditionalDiT(
            {key: features[key] for key in config.base_keys},
            action_dim,
            config,
            droppable=priority.deprioritized if config.phase == "cfg" else (),
        )
        # Residual levels 1 .. n-1 of an n-group priority: the last is trained, the others are frozen.
        levels = [{key: features[key] for key in keys} for keys in priority.levels[1 : config.n_residual_levels + 1]]
        self.frozen_residuals = nn.ModuleList(self._make_residual(level, action_dim) for level in levels[:-1])
        self.residual = self._make_residual(levels[-1], action_dim) if levels else None
        # The checkpoint the base's weights were loaded from (None: a base, or a saved residual checkpoint,
        # whose weights hold the base; its config records the source).
        self.base_source: str | None = None
        if config.phase == "residual":
            if config.base_path is not None:  # else a saved residual checkpoint: the base is in its weights
                self.base_source = load_base(self)
            for frozen in (self.base, self.frozen_residuals):
                frozen.requires_grad_(False)
                frozen.eval()

        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            prediction_type="epsilon",
        )
        # The chunk's sampler (--policy.sampler; ddim: DDIMScheduler.from_config(...).set_timesteps(steps)).
        self.sampler = make_sampler(config.sampler, self.noise_scheduler, config.num_inference_steps)
        self._int8: Int8Inference | None = None  # int8 copies for inference, set by from_pretrained
        if config.crop_shape is not None:
            self._train_crop = transforms.RandomCrop(config.crop_shape)
            self._eval_crop = transforms.CenterCrop(config.crop_shape)
        self.reset()

    # --- construction -----------------------------------------------------------------------

    def _make_residual(self, features, action_dim: int):
        config = self.config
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
        """Clear the observation and action queues; call on ``env.reset()``. Logs the finished
        episode's fallbacks to the base, if any."""
        self._monitor.reset()
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self.input_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, None]:
        """Denoising loss on a batch with actions (B, H, A) and observations (B, T, ...).

        With the dataset's frame ``index`` in the batch (every ``lerobot-train`` batch), each sample's
        noise, timestep and CFG drop come from a generator keyed by ``(seed, step, frame)`` and the
        image crop from one keyed by ``(seed, step)``; without it, from the global RNG.
        """
        actions = batch[ACTION]
        keys = frame_keys(batch)
        if keys is not None and len(keys) != actions.shape[0]:
            keys = None
        uniforms = None
        if self.training:
            hold_default_process_group()  # so that a multi-process run ends (see process_group.py)
            crops = None if keys is None else crop_generator(self._draw_seed, self._train_steps)
            observations = self._observations(batch, crop_generator=crops)
            _check_finite({ACTION: actions})
            self.constant_frames.record(observations)
            if keys is None:
                noise = torch.randn_like(actions)
                timesteps = torch.randint(
                    0, self.config.num_train_timesteps, (actions.shape[0],), device=actions.device
                )
            else:
                noise, timesteps, uniforms = training_draws(
                    actions, self.config.num_train_timesteps, self._draw_seed, self._train_steps, keys
                )
            self._train_steps += 1
        else:  # lerobot-train's held-out evaluation (--dataset.eval_split): the same draws every round
            observations = self._observations(batch)
            _check_finite({ACTION: actions})
            noise, timesteps, uniforms = validation_draws(
                actions, self.config.num_train_timesteps, keys, batch_index=self._validation.batches
            )
        noisy_actions = self.noise_scheduler.add_noise(actions, noise, timesteps)
        with self._autocast():
            predicted = self._training_noise(noisy_actions, timesteps, observations, uniforms)
        loss = F.mse_loss(predicted.float(), noise, reduction="none").mean(dim=(1, 2))
        if not self.training:
            self._validation.add(loss, keys)
        return (loss.mean() if reduction == "mean" else loss), None

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
    ) -> Tensor:
        """The ``n_action_steps`` actions to execute from the observations in ``batch``:
        (B, n_action_steps, A), in the normalised action space.

        ``batch`` holds each input as (B, n_obs_steps, ...) or as a single frame (B, ...), which
        stands for the whole observation window (what LeRobot's RTC and async paths pass).
        ``inference_delay`` and ``prev_chunk_left_over`` (L, A) or (B, L, A): real-time chunking
        (``lerobot-rollout --inference.type=rtc``); the chunk inpaints the left-over of the previous
        one, its first ``inference_delay`` actions equal to it (``chunk_inpainting``).
        """
        self._require_inputs(batch)
        self._monitor.observe(_latest_frame(batch, self.config.input_features))
        observations = self._observations(batch, inference=True)
        prefix = chunk_prefix(
            prev_chunk_left_over,
            inference_delay,
            self.config.rtc_config,
            batch=_batch_size(observations),
            horizon=self.config.horizon,
            action_dim=self.config.action_feature.shape[0],
            start=self.config.n_obs_steps - 1,
            chunk_length=self.config.n_action_steps,
        )
        return self._chunk(observations, noise, prefix)

    def supports_rtc(self) -> bool:
        """``lerobot-rollout --inference.type=rtc`` is supported (``predict_action_chunk``)."""
        return True

    def _residual_weight(self, observations: dict[str, Tensor | None], record: bool = True) -> Tensor | None:
        """Each residual level's weight per sample for one chunk, (B, L) (cfg: the guidance term's,
        L = 1): ``residual_scale``, and 0 where a de-prioritised input that the level reads failed
        and ``on_deprioritized_failure=base`` (a chain keeps the levels below the failed input's
        group); None for the plain composition (scale 1, nothing failed) and for a base. Failed
        inputs are replaced by zeros (in place, in ``observations``) so that the encoders stay
        finite. ``record``: count the chunk and log its failures (not for a diagnostic re-run)."""
        config = self.config
        if config.phase == "base":
            return None
        batch = _batch_size(observations)
        device = next(x for x in observations.values() if x is not None).device
        failures = self._monitor.check(observations, batch, device)
        if failures.reasons and config.on_deprioritized_failure == "error":
            key, reason = failures.first()
            raise ValueError(
                f"De-prioritised input '{key}' failed ({reason}) with --policy.on_deprioritized_failure=error; "
                "'base' acts on the FDP base alone instead."
            )
        fall_back = config.on_deprioritized_failure == "base"
        if record:
            self._monitor.record(failures, fell_back=fall_back)
        if not (fall_back and failures.reasons) and config.residual_scale == 1.0:
            return None
        levels = max(config.n_residual_levels, 1)
        weight = torch.full((batch, levels), float(config.residual_scale), device=device)
        if fall_back and failures.reasons:
            priority = self._priority
            for key, failed in failures.samples.items():  # level j reads groups 0 .. j
                reads = torch.arange(1, levels + 1, device=device) >= priority.group_of(key)  # (L,)
                weight = weight.masked_fill(failed[:, None] & reads[None, :], 0.0)
            for key, failed in failures.samples.items():  # each key zeroed in its own failed samples only
                x = observations[key]
                if x is None:
                    shape = (batch, config.n_obs_steps, *self._input_shape(key))
                    observations[key] = torch.zeros(shape, device=device)
                else:
                    mask = failed.view(-1, *[1] * (x.ndim - 1))
                    observations[key] = torch.where(mask, torch.zeros_like(x), x)
        return weight

    def _input_shape(self, key: str) -> tuple[int, ...]:
        """The shape of one observation of ``key`` as the networks read it (images cropped)."""
        shape = tuple(self.config.input_features[key].shape)
        if key in self.config.image_features and self.config.crop_shape is not None:
            shape = (shape[0], *self.config.crop_shape)
        return shape

    def _chunk(self, observations: dict[str, Tensor], noise: Tensor | None, prefix: ChunkPrefix | None = None):
        """The executed slice of a sampled chunk: (B, n_action_steps, A)."""
        residual_weight = self._residual_weight(observations)
        actions = self._sample(observations, noise, prefix, residual_weight)
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, A) per call; a new chunk is sampled every ``n_action_steps`` calls from the
        last ``n_obs_steps`` observations. Every call must hold every input but a de-prioritised one
        under ``on_deprioritized_failure=base`` (its history is then dropped, not reused): a missing
        input raises naming it, even between chunks, rather than acting on its stale history."""
        batch = {key: value for key, value in batch.items() if key != ACTION}
        self._require_inputs(batch)
        self._monitor.observe(batch)
        for key in self._monitor.keys:  # a de-prioritised input gone: its history is stale, not current
            if key not in batch:
                self._queues[key].clear()
        self._queues = populate_queues(self._queues, batch)
        if not self._queues[ACTION]:
            history = {key: torch.stack(list(self._queues[key]), dim=1) for key in self.input_keys if self._queues[key]}
            self._queues[ACTION].extend(self._chunk(self._observations(history, inference=True), noise).transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _tolerated_missing(self) -> tuple[str, ...]:
        """The inputs that may be absent at inference: the de-prioritised ones when the policy acts on
        the levels below them instead (``on_deprioritized_failure=base``)."""
        return self._monitor.keys if self.config.on_deprioritized_failure == "base" else ()

    def _require_inputs(self, batch: dict[str, Tensor]) -> None:
        """Raise naming the first input this policy reads that ``batch`` lacks (and may not)."""
        tolerated = self._tolerated_missing()
        for key in self.input_keys:
            if key not in batch and key not in tolerated:
                why = (
                    "a prioritised input has no fallback"
                    if key not in self.deprioritized_keys
                    else f"--policy.on_deprioritized_failure={self.config.on_deprioritized_failure} needs it"
                )
                raise KeyError(
                    f"Observation '{key}' is missing; this FDP policy reads {list(self.input_keys)} ({why}; "
                    "its last frame would be stale)."
                )

    @torch.no_grad()
    def validation_loss(self, batches) -> float:
        """The held-out loss of the EMA weights over preprocessed ``batches``, scored in this process as
        one of lerobot-train's evaluation rounds is (the value ``validation.json`` records)."""
        was_training = self.training
        self.eval()
        self._validation.close_round()  # nothing pending
        for batch in batches:
            self.forward(batch)
        self._validation.close_round()
        self.train(was_training)
        return self._validation.last

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step (on every process): advance the EMA of the
        weights; share what the cameras showed in training between processes."""
        self.constant_frames.sync()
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
        frozen base and frozen residual levels always stay in eval mode."""
        super().train(mode)
        if self.config.phase == "residual":
            self.base.eval()
            self.frozen_residuals.eval()
        self._set_ema_weights(not mode)
        if mode:
            self._validation.close_round(step=self._train_steps)
        return self

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """``model.safetensors`` holds the EMA weights; a trained policy adds its training state
        (``TRAINING_STATE_FILE``), except in a hub upload (``push_to_hub``, ``push_model_to_hub``: an
        inference artefact) and under FSDP (the local parameters are shards). ``state_dict``: LeRobot
        0.6.1's (``lerobot_api``: later LeRobot saves as every process calls it, the main one writing)."""
        config, self.config = self.config, self.config.self_contained(self.base_source)
        try:
            with self._ema_weights():
                save_lerobot_weights(super()._save_pretrained, save_directory, state_dict)
        finally:
            self.config = config
        if not writes_files():
            return
        if self._validation.history:  # the loss at this checkpoint's step, and the curve so far
            step = self._train_steps
            write_validation(save_directory, step, self._validation.at(step), self._validation.history)
        if (not self._saving_for_hub and (self._train_steps or self._ema is not None)
                and whole_state(self, state_dict)):
            self._save_training_state(Path(save_directory) / TRAINING_STATE_FILE)

    @contextmanager
    def _for_hub(self):
        saving, self._saving_for_hub = self._saving_for_hub, True
        try:
            yield
        finally:
            self._saving_for_hub = saving

    def push_to_hub(self, *args, **kwargs):
        """LeRobot's, which after 0.6.1 is how ``lerobot-train --policy.push_to_hub`` uploads the policy."""
        with self._for_hub():
            return super().push_to_hub(*args, **kwargs)

    def push_model_to_hub(self, *args, **kwargs):
        """LeRobot 0.6.1's upload (deprecated after: it calls ``push_to_hub``)."""
        with self._for_hub():
            return super().push_model_to_hub(*args, **kwargs)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, training_state: bool | None = None, **kwargs) -> Self:
        """LeRobot's loader (the EMA weights of ``model.safetensors``), then, when resuming, the
        training state saved next to them.

        ``training_state=None`` restores it when lerobot-train resumes a run: ``make_policy`` passes
        the dataset's statistics (a training run) and ``--policy.path`` is not on the command line
        (``lerobot-train --resume=true --config_path=...``; ``--policy.path`` fine-tunes the saved
        EMA weights with a fresh EMA and optimizer instead). lerobot-eval and plain
        ``from_pretrained`` calls pass no statistics and load the EMA weights alone.

        Such an inference load with ``inference_quantization=int8`` also builds the int8 copies that
        sampling uses (``quantization.Int8Inference``); it raises here where int8 cannot run. A
        training run (dataset statistics given) samples in float32.
        """
        policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        if training_state is None:
            training_state = kwargs.get("dataset_stats") is not None and parser.get_path_arg("policy") is None
        if training_state:
            path = Path(pretrained_name_or_path) / TRAINING_STATE_FILE
            if path.is_file():
                policy._load_training_state(path)
            else:
                logging.warning(
                    "FDP: no %s in '%s': training continues from its EMA weights with a fresh EMA.",
                    TRAINING_STATE_FILE,
                    pretrained_name_or_path,
                )
        inference = not training_state and kwargs.get("dataset_stats") is None
        if policy.config.inference_quantization == "int8" and inference:
            policy._int8 = Int8Inference(policy)
        return policy

    def _trainable_names(self) -> list[str]:
        return [name for name, p in self.named_parameters() if p.requires_grad]

    def _save_training_state(self, path: Path) -> None:
        """Raw weights and EMA shadow of the trainable parameters only (a residual's frozen base is in
        ``model.safetensors``), with the EMA step, the training step and the draw seed."""
        metadata = {
            "format": TRAINING_STATE_FORMAT,
            "train_steps": str(self._train_steps),
            "draw_seed": str(self._draw_seed),
        }
        tensors = {}
        if self._ema is not None:
            parameters = self._trainable_parameters()
            raw = self._ema.temp_stored_params if self._ema_active else parameters
            for name, weight, shadow in zip(self._trainable_names(), raw, self._ema.shadow_params, strict=True):
                tensors[f"raw.{name}"] = weight.detach().cpu().contiguous()
                tensors[f"ema.{name}"] = shadow.detach().cpu().contiguous()
            metadata["ema_step"] = str(self._ema.optimization_step)
        save_file(tensors, str(path), metadata=metadata)

    def _load_training_state(self, path: Path) -> None:
        """Restore what ``_save_training_state`` wrote: the EMA (shadow and step) and the raw weights,
        which go into the parameters when the policy next enters train mode (in eval mode the EMA
        weights, those of ``model.safetensors``, stay in)."""
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
        self._train_steps = int(metadata.get("train_steps", 0))
        self._draw_seed = int(metadata.get("draw_seed", self._draw_seed))
        names, parameters = self._trainable_names(), self._trainable_parameters()
        saved = {key.split(".", 1)[1] for key in tensors if key.startswith("raw.")}
        if saved and saved != set(names):
            raise ValueError(
                f"{path} does not fit this policy's trainable parameters: missing {sorted(set(names) - saved)}, "
                f"unexpected {sorted(saved - set(names))}."
            )
        if not saved:
            return
        raw = [tensors[f"raw.{name}"] for name in names]
        self._set_ema_weights(False)
        if not self.config.use_ema or "ema_step" not in metadata:
            with torch.no_grad():
                for parameter, weight in zip(parameters, raw, strict=True):
                    parameter.copy_(weight)
            return
        self._ema = EMAModel(
            parameters, decay=self.config.ema_decay, use_ema_warmup=True, power=self.config.ema_power
        )
        self._ema.shadow_params = [
            tensors[f"ema.{name}"].to(device=p.device, dtype=p.dtype) for name, p in zip(names, parameters, strict=True)
        ]
        self._ema.optimization_step = int(metadata["ema_step"])
        with torch.no_grad():
            for parameter, weight in zip(parameters, raw, strict=True):
                parameter.copy_(weight)
        self._ema_active = False
        self._set_ema_weights(not self.training)  # eval mode: the EMA weights in, the raw ones stored

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        return build_model_card(self.config, dataset_repo_id, license=license, tags=tags)

    # --- noise prediction -------------------------------------------------------------------

    @property
    def residual_levels(self) -> list[nn.Module]:
        """The residual networks, lowest level first: the frozen ones, then the trained one."""
        return [*self.frozen_residuals, self.residual] if self.residual is not None else []

    def _context(self, observations: dict[str, Tensor]) -> tuple[Tensor, tuple[Tensor, ...] | Tensor | None]:
        """Observation encodings, computed once per chunk: (base conditioning, one context per
        residual level); cfg: (conditioning on all inputs, on the prioritised ones); a base: (its
        conditioning, None)."""
        base_cond = self.base.encode(observations)
        if self.config.phase == "cfg":
            batch = base_cond.shape[0]
            drop_all = {
                key: torch.ones(batch, dtype=torch.bool, device=base_cond.device)
                for key in self.deprioritized_keys
            }
            return base_cond, self.base.encode(observations, drop_all)
        if self.config.phase == "base":
            return base_cond, None
        return base_cond, tuple(level.encode(observations) for level in self.residual_levels)

    def _predicted_noise(
        self,
        x: Tensor,
        timesteps: Tensor,
        context,
        modulations: dict | None = None,
        residual_weight: Tensor | None = None,
    ) -> Tensor:
        """The sampling rule of each method. (B, H, A) -> (B, H, A). ``modulations``: this step's
        precomputed AdaLN modulations (``_step_modulations``), else they are computed here.
        ``residual_weight`` (B, L): each residual level's (cfg: the guidance term's) weight per
        sample (``_residual_weight``); None is weight 1."""
        config = self.config
        base_cond, other = context  # (B, D); per level (B, S, D) or (B, D); cfg's (B, D)
        base_mod, residual_mod = (modulations["base"], modulations["residual"]) if modulations else (None, None)
        if config.phase == "base":
            return self.base(x, timesteps, base_cond, modulations=base_mod)  # (B, H, A)
        if config.phase == "cfg":
            both = self.base(
                torch.cat([x, x]),
                torch.cat([timesteps, timesteps]),
                torch.cat([base_cond, other]),
                modulations=base_mod,
            )  # (2B, H, A)
            full, prioritized = both.chunk(2)  # 2 x (B, H, A)
            if residual_weight is not None:  # (B, 1) -> (B, H, A)
                return prioritized + residual_weight.view(-1, 1, 1) * (1 + config.cfg_weight) * (full - prioritized)
            return (1 + config.cfg_weight) * full - config.cfg_weight * prioritized  # (B, H, A)
        weights = [None] * len(other) if residual_weight is None else residual_weight.T.to(x.dtype)  # L x (B,)
        residual_mod = residual_mod or [None] * len(other)
        if config.composition == "blockwise":
            block_residuals = None  # summed over the levels, lowest first: n_layers x (B, H, D)
            for level, level_context, weight in zip(self.residual_levels, other, weights, strict=True):
                outputs = level(x, timesteps, level_context)  # n_layers x (B, H, D)
                if weight is not None:
                    outputs = [weight.view(-1, 1, 1) * r for r in outputs]
                if block_residuals is not None:
                    outputs = [below + r for below, r in zip(block_residuals, outputs, strict=True)]
                block_residuals = outputs
            # (B, H, A)
            return self.base(x, timesteps, base_cond, block_residuals=block_residuals, modulations=base_mod)
        eps = self.base(x, timesteps, base_cond, modulations=base_mod)  # (B, H, A)
        levels = zip(self.residual_levels, other, weights, residual_mod, strict=True)
        for level, level_context, weight, level_mod in levels:
            scale = config.poco_weight if config.composition == "poco" else 1.0
            if weight is not None:
                scale = scale * weight.view(-1, 1, 1)
            eps = eps + scale * level(x, timesteps, level_context, modulations=level_mod)  # (B, H, A)
        return eps

    def _training_noise(
        self, x: Tensor, timesteps: Tensor, observations: dict[str, Tensor], uniforms: Tensor | None = None
    ) -> Tensor:
        """The prediction the loss compares with the true noise. The frozen base has no trainable
        parameters, so in the residual phase the loss is ``||eps - eps_theta - eps_phi||^2``.
        ``uniforms``: (B,) keyed draws for CFG's drop (else the global RNG)."""
        config = self.config
        if config.phase == "cfg":
            drop = self._cfg_drop(x.shape[0], x.device, uniforms)
            return self.base(x, timesteps, self.base.encode(observations, drop))
        if config.phase == "residual" and config.composition == "poco":  # two groups: one residual level
            return self.residual(x, timesteps, self.residual.encode(observations))
        return self._predicted_noise(x, timesteps, self._context(observations))

    def _cfg_drop(self, batch: int, device: torch.device, uniforms: Tensor | None = None) -> dict[str, Tensor]:
        """CFG training's drop mask: one draw per sample, shared by every de-prioritised key, so a
        sample is conditioned on all modalities or, with probability ``cfg_drop_prob``, on the
        prioritised group alone (the two conditions sampling composes), never on part of the group.
        {key: (B,) bool}."""
        uniforms = torch.rand(batch, device=device) if uniforms is None else uniforms  # (B,)
        dropped = uniforms < self.config.cfg_drop_prob  # (B,)
        return dict.fromkeys(self.deprioritized_keys, dropped)

    def _sample(
        self,
        observations: dict[str, Tensor],
        noise: Tensor | None,
        prefix: ChunkPrefix | None = None,
        residual_weight: Tensor | None = None,
    ) -> Tensor:
        """The sampler (``--policy.sampler``: DDIM, DPM-Solver++ or UniPC, ``samplers``) over the
        composed noise prediction. Returns the whole chunk (B, H, A); with a ``prefix``, each step's
        prediction is pulled towards it (``ChunkPrefix.guide``); ``residual_weight`` (B,) weighs the
        residual (``_residual_weight``).

        Everything fixed within a chunk is computed once: the observation encodings and the AdaLN
        modulations of the networks whose conditioning does not depend on the noisy actions, for
        all steps in one batch. The chunk itself stays float32; the networks run in ``dtype``, or,
        for a policy loaded with ``inference_quantization=int8``, with int8 Linears in eval mode.
        """
        int8 = self._int8.swapped(self) if self._int8 is not None and not self.training else nullcontext()
        with int8:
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
                    eps = denoise(x, timesteps, context, modulations, residual_weight).float()  # (B, H, A)
                if prefix is not None:
                    eps = prefix.guide(eps, x, self.sampler.alphas_cumprod[int(t)].to(x.device))
                x = self.sampler.step(eps, t, x).prev_sample  # (B, H, A), float32
        return x

    def _step_modulations(self, context) -> list[dict[str, list[Tensor] | None]]:
        """Per sampling step, the AdaLN modulations of the base (and of an output/PoCo residual, whose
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
        if config.phase == "residual" and config.composition != "blockwise":  # per step, one list per level
            per_level = [per_step(level.dit, c) for level, c in zip(self.residual_levels, other, strict=True)]
            residual = [list(step) for step in zip(*per_level, strict=True)]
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

    def _observations(
        self, batch: dict[str, Tensor], crop_generator: torch.Generator | None = None, inference: bool = False
    ) -> dict[str, Tensor | None]:
        """The inputs this policy uses, checked and shaped (B, T, *feature shape); images cropped
        (in training, one random window per camera for the whole batch, its offsets drawn from
        ``crop_generator`` if given). At ``inference`` with ``on_deprioritized_failure=base``, a missing
        de-prioritised input is None and its non-finite values are left to ``_residual_weight``."""
        tolerated = self._tolerated_missing() if inference else ()
        observations = {}
        for key in self.input_keys:
            if key not in batch and key in tolerated:
                observations[key] = None
                continue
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
        _check_finite({key: x for key, x in observations.items() if key not in tolerated})
        if self.config.crop_shape is not None:
            crop = self._train_crop if self.training else self._eval_crop
            if self.training and crop_generator is not None:  # one window per camera, drawn in key order
                crop = _KeyedCrop(self.config.crop_shape, crop_generator)
            for key in self.config.image_features:
                if observations.get(key) is not None:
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


class _KeyedCrop:
    """``RandomCrop(shape)`` with its offsets from ``generator``: like torchvision's crop of a batch
    tensor, one window per call (per camera) for all of its images."""

    def __init__(self, shape, generator: torch.Generator):
        self.shape, self.generator = tuple(shape), generator

    def __call__(self, images: Tensor) -> Tensor:  # (N, C, H, W) -> (N, C, h, w)
        (height, width), (h, w) = images.shape[-2:], self.shape
        top = int(torch.randint(0, height - h + 1, (1,), generator=self.generator))
        left = int(torch.randint(0, width - w + 1, (1,), generator=self.generator))
        return images[..., top : top + h, left : left + w]


def _batch_size(observations: dict[str, Tensor | None]) -> int:
    return next(x for x in observations.values() if x is not None).shape[0]


def _latest_frame(batch: dict[str, Tensor], features) -> dict[str, Tensor]:
    """The newest observation of each input in ``batch``: {key: (B, *feature shape)}."""
    frame = {}
    for key, x in batch.items():
        if key in features and isinstance(x, Tensor):
            frame[key] = x[:, -1] if x.ndim == len(features[key].shape) + 2 else x
    return frame


def _check_finite(tensors: dict[str, Tensor]) -> None:
    """Raise naming the first key holding NaN or inf (one device sync for all keys)."""
    flags = torch.stack([torch.isfinite(x).all() for x in tensors.values()])
    if not bool(flags.all()):
        bad = next(key for key, ok in zip(tensors, flags.tolist(), strict=True) if not ok)
        raise ValueError(f"'{bad}' contains NaN or inf values.")


def _train_schedule() -> tuple[int | None, int | None]:
    """``lerobot-train``'s ``--eval_steps`` and ``--save_freq`` (their defaults when not given), or
    ``(None, None)`` when they are not on the command line (a resume from a saved train config)."""
    from lerobot.configs.train import TrainPipelineConfig

    eval_steps, save_freq = parser.parse_arg("eval_steps"), parser.parse_arg("save_freq")
    if eval_steps is None:
        return None, None
    defaults = TrainPipelineConfig.__dataclass_fields__
    return int(eval_steps), int(save_freq if save_freq is not None else defaults["save_freq"].default)
