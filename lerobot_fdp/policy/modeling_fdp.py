"""FDPPolicy: Factorized Diffusion Policies as a LeRobot ``PreTrainedPolicy``.

LeRobot's adapter over ``FDPModel`` (``fdp_model.py``: the networks, their composition, sampling and
the loss), as LeRobot's ``DiffusionPolicy`` is over ``DiffusionModel``: the observation and action
queues, the inputs' checks and the fallback to the levels below a failed input (``input_health``),
real-time chunking's prefix, and LeRobot's files (save, load, hub). The training run's own state, the
EMA, the step and the draw seed, is ``lifecycle`` (``training_lifecycle.py``).

Shapes: ``B`` batch, ``T = n_obs_steps``, ``H = horizon``, ``A`` action dim.
"""

import logging
from collections import deque
from contextlib import contextmanager
from pathlib import Path
from typing import Self

import torch
import torchvision.transforms.v2 as transforms
from lerobot.configs import parser
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_fdp.policy import rollout_seeds
from lerobot_fdp.policy.base_checkpoint import load_base, refuse_generic_fine_tuning
from lerobot_fdp.policy.chunk_inpainting import chunk_prefix
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.cpu_speed import warn_of_slow_settings
from lerobot_fdp.policy.draws import crop_generator, frame_keys, training_draws, validation_draws
from lerobot_fdp.policy.episode_noise import EpisodeNoise
from lerobot_fdp.policy.fdp_model import FDPModel
from lerobot_fdp.policy.inference_weights import ReducedPrecisionWeights
from lerobot_fdp.policy.input_health import ConstantFrames, InputMonitor
from lerobot_fdp.policy.lerobot_api import check_train_flags, save_lerobot_weights, whole_state, writes_files
from lerobot_fdp.policy.model_card import build_model_card
from lerobot_fdp.policy.quantization import Int8Inference
from lerobot_fdp.policy.training_lifecycle import TRAINING_STATE_FILE, TrainingLifecycle
from lerobot_fdp.policy.validation import check_validation_schedule, write_validation

# The checkpoint keeps the networks at its top level (``base.``, ``frozen_residuals.``, ``residual.``),
# as every FDP checkpoint has since the first: the policy's state dict drops the ``model.`` of its
# ``FDPModel`` and loading adds it back (``_checkpoint_keys``).
MODEL_PREFIX = "model."
NETWORKS = ("base.", "frozen_residuals.", "residual.")


class FDPPolicy(PreTrainedPolicy):
    """Base DiT ``eps_theta(x_t, y^{1:k}, t)`` plus, in the residual phase, a residual
    ``eps_phi(x_t, y^{1:M}, t)`` trained over the frozen base; sampled on their composition (DDIM by
    default, ``--policy.sampler``). With a chained priority (``a>b>c``) one residual level per group
    after the first, the lower ones frozen (``FDPModel``)."""

    config_class = FDPConfig
    name = "fdp"

    def __init__(self, config: FDPConfig, **kwargs):
        """``kwargs``: what ``make_policy`` passes (``dataset_stats``, ``dataset_meta``); read only to
        refuse a lerobot-train run's bad flags before its first step."""
        refuse_generic_fine_tuning(config, kwargs.get("dataset_stats"))
        if kwargs.get("dataset_stats") is not None:  # a lerobot-train run: refuse before its first step
            check_validation_schedule(*_train_schedule())
            check_train_flags()  # LeRobot's --ema.enable, sharding, gradient accumulation (after 0.6.1)
        super().__init__(config)
        config.validate_features()
        warn_of_slow_settings(config.device, config.dtype, "none")  # bf16 emulated on this CPU
        self.config = config
        self.model = FDPModel(config)
        self.register_state_dict_post_hook(_checkpoint_keys)  # the checkpoint's keys (see NETWORKS)
        self.register_load_state_dict_pre_hook(_model_keys)
        self.register_load_state_dict_post_hook(_reported_keys)
        self.lifecycle = TrainingLifecycle(self.model, config.use_ema, config.ema_decay, config.ema_power)
        self._saving_for_hub = False
        self.input_keys = config.used_keys
        self._priority = config.resolved_priority  # parsed once, not per chunk
        self.deprioritized_keys = self._priority.deprioritized
        # Failed de-prioritised inputs at inference (on_deprioritized_failure); a base reads none.
        composition = self.model.composition
        self.monitor = InputMonitor(
            self.deprioritized_keys if composition.reads_deprioritized else (),
            config.image_features,
            config.frozen_input_steps,
            fallback="the levels below the failed input's group" if config.n_residual_levels > 1 else "the base alone",
            constant_check=config.constant_input_check,
        )
        # What the de-prioritised cameras showed in training: a constant frame like those is not a failure.
        self.constant_frames = ConstantFrames({key: self._input_shape(key) for key in self.monitor.image_keys})
        self.monitor.constant_frames = self.constant_frames
        # The checkpoint the base's weights were loaded from (None: a base, or a saved residual
        # checkpoint, whose weights hold the base; its config records the source).
        self.base_source: str | None = load_base(self) if config.base_path is not None else None
        self.model.freeze()
        if config.crop_shape is not None:
            self._train_crop = transforms.RandomCrop(config.crop_shape)
            self._eval_crop = transforms.CenterCrop(config.crop_shape)
        # Each chunk's initial noise, keyed by its episode (lerobot-eval names the env seeds).
        self.episode_noise = EpisodeNoise()
        rollout_seeds.install()
        self.reset()

    # The checkpoint's top-level names, resolvable as attributes: every state-dict key is an attribute
    # path of the policy, as torch's tools assume (DCP's get_model_state_dict, which LeRobot after 0.6.1
    # calls on a sharded policy, walks the keys with getattr).
    base = property(lambda self: self.model.base, doc="``model.base`` (the checkpoint's ``base.``).")
    frozen_residuals = property(lambda self: self.model.frozen_residuals, doc="``model.frozen_residuals``.")
    residual = property(lambda self: self.model.residual, doc="``model.residual``.")

    # --- LeRobot policy API -----------------------------------------------------------------

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return self.lifecycle.parameters

    def reset(self) -> None:
        """Clear the observation and action queues; call on ``env.reset()``. Logs the finished
        episode's fallbacks to the base, if any. The next episodes' noise is keyed by the seeds given to
        ``episode_noise.expect`` before this call, else by their first observations (``episode_noise``)."""
        self.monitor.reset()
        self.episode_noise.reset()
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
        lifecycle, steps = self.lifecycle, self.config.num_train_timesteps
        uniforms = None
        if self.training:
            crops = None if keys is None else crop_generator(lifecycle.draw_seed, lifecycle.steps)
            observations = self.prepare_observations(batch, crop_generator=crops)
            _check_finite({ACTION: actions})
            self.constant_frames.record(observations)
            if keys is None:
                noise = torch.randn_like(actions)
                timesteps = torch.randint(0, steps, (actions.shape[0],), device=actions.device)
            else:
                noise, timesteps, uniforms = training_draws(actions, steps, lifecycle.draw_seed, lifecycle.steps, keys)
            lifecycle.steps += 1
        else:  # lerobot-train's held-out evaluation (--dataset.eval_split): the same draws every round
            observations = self.prepare_observations(batch)
            _check_finite({ACTION: actions})
            batch_index = lifecycle.validation.batches
            noise, timesteps, uniforms = validation_draws(actions, steps, keys, batch_index=batch_index)
        loss = self.model.loss(actions, observations, noise, timesteps, uniforms)  # (B,)
        if not self.training:
            lifecycle.validation.add(loss, keys)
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
        one, its first ``inference_delay`` actions equal to it (``chunk_inpainting``). ``noise``
        (B, H, A): the chunk's initial noise; by default the episode's next (``episode_noise``).
        """
        self._require_inputs(batch)
        self.monitor.observe(_latest_frame(batch, self.config.input_features))
        observations = self.prepare_observations(batch, inference=True)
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
        return self._chunk(observations, self._noise(batch, observations, noise), prefix)

    def supports_rtc(self) -> bool:
        """``lerobot-rollout --inference.type=rtc`` is supported (``predict_action_chunk``)."""
        return True

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, A) per call; a new chunk is sampled every ``n_action_steps`` calls from the
        last ``n_obs_steps`` observations. Every call must hold every input but a de-prioritised one
        under ``on_deprioritized_failure=base`` (its history is then dropped, not reused): a missing
        input raises naming it, even between chunks, rather than acting on its stale history. ``noise``
        (B, H, A): the next chunk's initial noise; by default the episode's next (``episode_noise``):
        never the global RNG."""
        batch = {key: value for key, value in batch.items() if key != ACTION}
        self._require_inputs(batch)
        self.monitor.observe(batch)
        for key in self.monitor.keys:  # a de-prioritised input gone: its history is stale, not current
            if key not in batch:
                self._queues[key].clear()
        self._queues = populate_queues(self._queues, batch)
        if self.chunk_due:
            window = self.observation_window()
            observations = self.prepare_observations(window, inference=True)
            chunk = self._chunk(observations, self._noise(window, observations, noise))  # (B, n_action_steps, A)
            self._queues[ACTION].extend(chunk.transpose(0, 1))
        return self._queues[ACTION].popleft()

    # --- what the tools read (lerobot-fdp-inspect, influence, int8) -------------------------

    @property
    def chunk_due(self) -> bool:
        """True when the next ``select_action`` samples a new chunk (no queued action left)."""
        return not self._queues[ACTION]

    def observation_window(self) -> dict[str, Tensor]:
        """The queued observations ``select_action`` samples from: {key: (B, T, ...)} of the inputs with
        any history."""
        return {key: torch.stack(list(self._queues[key]), dim=1) for key in self.input_keys if self._queues[key]}

    def residual_weight(self, observations: dict[str, Tensor | None]) -> tuple[Tensor | None, dict[str, Tensor]]:
        """Each residual level's weight per sample for one chunk, (B, L) (CFG: the guidance term's,
        L = 1), and the observations the networks read: ``residual_scale``, and 0 where a
        de-prioritised input that the level reads failed and ``on_deprioritized_failure=base`` (a chain
        keeps the levels below the failed input's group), the failed inputs replaced by zeros in a new
        dict so that the encoders stay finite. The weight is None for scale 1 with nothing failed, and
        for a base. Counts nothing (a diagnostic); acting on a chunk counts it (``_chunk``)."""
        if self.model.composition.weighted_levels == 0:
            return None, observations
        return self._weigh(observations, self._failures(observations))

    def _failures(self, observations: dict[str, Tensor | None]):
        """The failed de-prioritised inputs of a chunk; raises under ``on_deprioritized_failure=error``."""
        batch = _batch_size(observations)
        device = next(x for x in observations.values() if x is not None).device
        failures = self.monitor.check(observations, batch, device)
        if failures.reasons and self.config.on_deprioritized_failure == "error":
            key, reason = failures.first()
            raise ValueError(
                f"De-prioritised input '{key}' failed ({reason}) with --policy.on_deprioritized_failure=error; "
                "'base' acts on the FDP base alone instead."
            )
        return failures

    def _weigh(self, observations: dict[str, Tensor | None], failures) -> tuple[Tensor | None, dict[str, Tensor]]:
        config, levels = self.config, self.model.composition.weighted_levels
        fall_back = config.on_deprioritized_failure == "base" and bool(failures.reasons)
        if not fall_back and config.residual_scale == 1.0:
            return None, observations
        batch = _batch_size(observations)
        device = next(x for x in observations.values() if x is not None).device
        weight = torch.full((batch, levels), float(config.residual_scale), device=device)
        if not fall_back:
            return weight, observations
        priority, observations = self._priority, dict(observations)
        for key, failed in failures.samples.items():  # level j reads groups 0 .. j
            reads = torch.arange(1, levels + 1, device=device) >= priority.group_of(key)  # (L,)
            weight = weight.masked_fill(failed[:, None] & reads[None, :], 0.0)
        for key, failed in failures.samples.items():  # each key zeroed in its own failed samples only
            x = observations[key]
            if x is None:
                observations[key] = torch.zeros((batch, config.n_obs_steps, *self._input_shape(key)), device=device)
            else:
                mask = failed.view(-1, *[1] * (x.ndim - 1))
                observations[key] = torch.where(mask, torch.zeros_like(x), x)
        return weight, observations

    def _noise(self, inputs: dict[str, Tensor], observations: dict[str, Tensor], noise: Tensor | None) -> Tensor:
        """``noise``, else the episodes' next initial noise (B, H, A), keyed as ``episode_noise`` says
        (``inputs``: the chunk's inputs as given, which key episodes without a seed)."""
        if noise is not None:
            return noise
        device = next(x for x in observations.values() if x is not None).device
        shape = (_batch_size(observations), self.config.horizon, self.config.action_feature.shape[0])
        read = {key: inputs[key] for key in self.input_keys if key in inputs}  # not a batch's bookkeeping keys
        return self.episode_noise.draw(read, shape, device)

    def _chunk(self, observations: dict[str, Tensor], noise: Tensor | None, prefix=None) -> Tensor:
        """The executed slice of a sampled chunk: (B, n_action_steps, A). Counts the chunk and logs its
        fallbacks."""
        weight = None
        if self.model.composition.weighted_levels:
            failures = self._failures(observations)
            self.monitor.record(failures, fell_back=self.config.on_deprioritized_failure == "base")
            weight, observations = self._weigh(observations, failures)
        actions = self.model.sample(observations, noise, prefix, weight)  # (B, H, A)
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]

    # --- inputs -----------------------------------------------------------------------------

    def _tolerated_missing(self) -> tuple[str, ...]:
        """The inputs that may be absent at inference: the de-prioritised ones when the policy acts on
        the levels below them instead (``on_deprioritized_failure=base``)."""
        return self.monitor.keys if self.config.on_deprioritized_failure == "base" else ()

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

    def _input_shape(self, key: str) -> tuple[int, ...]:
        """The shape of one observation of ``key`` as the networks read it (images cropped)."""
        shape = tuple(self.config.input_features[key].shape)
        if key in self.config.image_features and self.config.crop_shape is not None:
            shape = (shape[0], *self.config.crop_shape)
        return shape

    def prepare_observations(
        self, batch: dict[str, Tensor], crop_generator: torch.Generator | None = None, inference: bool = False
    ) -> dict[str, Tensor | None]:
        """The inputs this policy uses, checked and shaped (B, T, *feature shape); images cropped
        (in training, one random window per camera for the whole batch, its offsets drawn from
        ``crop_generator`` if given). At ``inference`` with ``on_deprioritized_failure=base``, a missing
        de-prioritised input is None and its non-finite values are left to ``residual_weight``."""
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

    # --- training ---------------------------------------------------------------------------

    @torch.no_grad()
    def validation_loss(self, batches) -> float:
        """The held-out loss of the EMA weights over preprocessed ``batches``, scored in this process as
        one of lerobot-train's evaluation rounds is (the value ``validation.json`` records)."""
        was_training, validation = self.training, self.lifecycle.validation
        self.eval()
        validation.close_round()  # nothing pending
        for batch in batches:
            self.forward(batch)
        validation.close_round()
        self.train(was_training)
        return validation.last

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step (on every process): advance the EMA of the
        weights; share what the cameras showed in training between processes."""
        self.constant_frames.sync()
        self.lifecycle.after_optimizer_step()

    def train(self, mode: bool = True) -> Self:
        """Eval mode swaps the EMA weights in; train mode swaps the trained ones back. The frozen
        networks always stay in eval mode (``FDPModel.train``)."""
        super().train(mode)
        self.lifecycle.use_ema_weights(not mode)
        if mode:
            self.lifecycle.validation.close_round(step=self.lifecycle.steps)
        return self

    # --- files ------------------------------------------------------------------------------

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """``model.safetensors`` holds the EMA weights; a trained policy adds its training state
        (``TRAINING_STATE_FILE``), except in a hub upload (``push_to_hub``, ``push_model_to_hub``: an
        inference artefact) and under FSDP (the local parameters are shards). ``state_dict``: LeRobot
        0.6.1's (``lerobot_api``: later LeRobot saves as every process calls it, the main one writing)."""
        config, self.config = self.config, self.config.self_contained(self.base_source)
        try:
            with self.lifecycle.ema_weights():
                save_lerobot_weights(super()._save_pretrained, save_directory, state_dict)
        finally:
            self.config = config
        if not writes_files():
            return
        lifecycle = self.lifecycle
        if lifecycle.validation.history:  # the loss at this checkpoint's step, and the curve so far
            step = lifecycle.steps
            write_validation(save_directory, step, lifecycle.validation.at(step), lifecycle.validation.history)
        if not self._saving_for_hub and lifecycle.started and whole_state(self, state_dict):
            lifecycle.save(Path(save_directory) / TRAINING_STATE_FILE)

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
        sampling uses (``quantization.Int8Inference``), and raises here where int8 cannot run; with a
        reduced-precision ``dtype`` it stores the networks' Linear and convolution weights in it once
        (``inference_weights.ReducedPrecisionWeights``: the same chunk as autocast's per-call casts). A
        training run (dataset statistics given) samples with its float32 weights.
        """
        policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        if training_state is None:
            training_state = kwargs.get("dataset_stats") is not None and parser.get_path_arg("policy") is None
        if training_state:
            path = Path(pretrained_name_or_path) / TRAINING_STATE_FILE
            if path.is_file():
                policy.lifecycle.load(path, eval_mode=not policy.training)
            else:
                logging.warning(
                    "FDP: no %s in '%s': training continues from its EMA weights with a fresh EMA.",
                    TRAINING_STATE_FILE,
                    pretrained_name_or_path,
                )
        inference = not training_state and kwargs.get("dataset_stats") is None
        if policy.config.inference_quantization == "int8" and inference:
            policy.model.inference_weights = Int8Inference(policy.model, swaps=policy.lifecycle)
            warn_of_slow_settings(policy.config.device, "float32", "int8")
        elif policy.config.dtype != "float32" and inference:
            policy.model.inference_weights = ReducedPrecisionWeights(policy.model, policy.config.torch_dtype,
                                                                     swaps=policy.lifecycle)
        return policy

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        return build_model_card(self.config, dataset_repo_id, license=license, tags=tags)


def _checkpoint_keys(module, state_dict, prefix, local_metadata) -> None:
    """State-dict hook: ``model.base.`` -> ``base.`` (the checkpoint's keys), in place, order kept."""
    inner = prefix + MODEL_PREFIX
    items = list(state_dict.items())
    state_dict.clear()
    for key, value in items:
        state_dict[prefix + key.removeprefix(inner) if key.startswith(inner) else key] = value


def _model_keys(module, state_dict, prefix, *args) -> None:
    """Load pre-hook: the checkpoint's ``base.`` -> ``model.base.`` (and the residuals'), in place."""
    for key in [k for k in state_dict if k.startswith(tuple(prefix + n for n in NETWORKS))]:
        state_dict[prefix + MODEL_PREFIX + key.removeprefix(prefix)] = state_dict.pop(key)


def _reported_keys(module, incompatible_keys) -> None:
    """Load post-hook: missing and unexpected keys named as in the checkpoint (no ``model.``)."""
    for names in (incompatible_keys.missing_keys, incompatible_keys.unexpected_keys):
        names[:] = [name.replace(MODEL_PREFIX, "", 1) if name.split(".")[0] == "model" else name for name in names]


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
