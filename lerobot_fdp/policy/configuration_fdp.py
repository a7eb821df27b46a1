"""Configuration of the FDP policy (``--policy.type=fdp``) and its baselines."""

from __future__ import annotations

import copy
import logging
import math
import numbers
from dataclasses import dataclass

import torch
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_fdp.datasets import install_lerobot_fixes
from lerobot_fdp.policy import base_checkpoint, quantization
from lerobot_fdp.policy.base_checkpoint import BASE_DEFAULTS
from lerobot_fdp.policy.input_health import CONSTANT_CHECKS
from lerobot_fdp.policy.priority import ModalityPriority, parse_priority, split_priority
from lerobot_fdp.policy.quantization import INT8_SCOPES, QUANTIZATIONS
from lerobot_fdp.policy.samplers import SAMPLERS, check_num_inference_steps

logger = logging.getLogger(__name__)

PHASES = ("base", "residual", "cfg")
COMPOSITIONS = ("blockwise", "output", "poco")
ZERO_LAYERS = ("conv", "linear")
FINAL_LAYER_INITS = ("gaussian", "zero")
BASE_SELECTIONS = ("last", "validation")
DTYPES = ("float32", "bfloat16", "float16")
ON_DEPRIORITIZED_FAILURE = ("base", "error", "ignore")

# BASE_DEFAULTS (imported above from base_checkpoint, its one source): the defaults of the fields the
# frozen base defines. A field left unset (None) takes its default in the base and cfg phases, and the
# base checkpoint's value in the residual phase; a value set explicitly must then agree with the base.
# Base-defined fields added after lerobot-fdp 0.1.0. A saved residual-phase config that predates them
# (it has no base_path to take them from) gets these, which leave a camera of at most 96x96 as 0.1.0
# read it: unresized and uncropped.
ADDED_AFTER_V0_1 = ("resize_shape", "crop_ratio")


@PreTrainedConfig.register_subclass("fdp")
@dataclass
class FDPConfig(PreTrainedConfig):
    """Factorized Diffusion Policy, and the DP-DiT, PoCo and CFG baselines.

    Phases (``phase``):
      - ``base``: a DiT conditioned on the prioritised group of ``priority`` only. With a single
        group it conditions on every modality jointly: the DP-DiT baseline.
      - ``residual``: takes the base from ``base_path``, freezes it and trains a residual on all
        modalities with ``||eps - eps_theta(y^{1:k}) - eps_phi(y^{1:M})||^2``; sampling uses
        ``eps_theta + eps_phi``. If ``base_path`` is itself a residual-phase checkpoint with the same
        priority groups, its residual is fine-tuned (few-shot adaptation) and its normalisation is
        kept; if ``priority`` has one group more than it (``prop>env-state>vision`` over a
        ``prop>env-state`` checkpoint), the whole checkpoint is frozen and a new residual level is
        trained on every group over it (chained priorities).
      - ``cfg``: classifier-free guidance baseline: one DiT on all modalities with the
        de-prioritised group dropped with probability ``cfg_drop_prob`` during training, sampled
        with ``(1 + w) eps(y^{1:M}) - w eps(y^{1:k})``, ``w = cfg_weight``.

    Fields marked *base-defined* describe the base network. Left unset (``None``) they take the
    paper's value (in brackets) in the base and cfg phases, and the base checkpoint's value in the
    residual phase, read when the policy or its dataset window is first built (no file or network
    I/O happens while the config is parsed). Set explicitly in the residual phase, they must agree
    with the base, or building the policy fails naming the flag.

    Args:
        n_obs_steps: *Base-defined* [2]. Observation steps the policy sees (the current one and
            ``n_obs_steps - 1`` before it).
        horizon: *Base-defined* [16]. Length of the predicted action chunk.
        n_action_steps: Actions of each chunk executed before the next chunk is sampled; at most
            ``horizon - n_obs_steps + 1``.
        normalization_mapping: *Base-defined* [VISUAL: MEAN_STD, STATE, ENV and ACTION: MIN_MAX].
            ``FeatureType`` name -> ``NormalizationMode`` for LeRobot's normaliser. The frozen base
            must see its inputs normalised as in its training, so a residual phase takes the base's.
        priority: The modality order, ``prioritised>rest`` (e.g. ``prop>vision``, ``vision>tactile``;
            see ``lerobot_fdp.policy.priority``). One group (``prop,vision``) conditions one model on
            everything. More than two groups (``prop>env-state>vision``) chain the factorisation: a
            base on the first group and one residual level per further group, each level trained by
            its own run over the frozen levels below it (``base_path``); ``cfg`` and ``poco`` take
            two groups. Within a group, features are concatenated in the order written.
        phase: ``base``, ``residual`` or ``cfg`` (above).
        composition: Residual phase: how base and residual are joined. ``blockwise`` (paper Fig. [c]:
            a ViT residual added to the base's blocks through zero layers), ``output`` (Fig. [b]: a
            second DiT whose zero-initialised output is added) or ``poco`` (a second DiT trained
            independently on all modalities, sampled with ``eps_theta + poco_weight * eps_phi``).
        zero_layer: Block-wise composition: the zero layer mapping each residual block's observation
            tokens onto the base's action tokens, ``conv`` (token-mixing 1x1 conv) or ``linear``.
        base_path: Residual phase: the base checkpoint (for a chain, the previous level's
            checkpoint). A checkpoint folder (``.../pretrained_model``, ``out/checkpoints/last``), a
            ``lerobot-train`` run folder (``out``: its last checkpoint, or with ``base_selection=validation``
            the one with the lowest held-out loss), or a hub repo id.
        base_source: Where the base came from, recorded once its weights live inside this policy (a
            saved residual checkpoint no longer needs ``base_path``). Set by the policy, not by users.
        base_selection: ``last``: ``base_path`` is the checkpoint to use (a run folder's
            ``checkpoints/last``, named in the log); ``validation``: ``base_path``
            is a base run trained with ``--dataset.eval_split`` and ``--eval_steps``, and its
            checkpoint with the lowest held-out loss is taken.
        poco_weight: PoCo's weight on the second model's noise prediction.
        cfg_drop_prob: CFG: probability of dropping the de-prioritised group in a training sample.
        cfg_weight: CFG: the guidance weight ``w``.
        dim_model: *Base-defined* [384]. DiT width (the residual uses the same).
        n_layers: *Base-defined* [12]. DiT blocks (the block-wise residual has as many).
        n_heads: *Base-defined* [6]. Attention heads; must divide ``dim_model``.
        mlp_ratio: *Base-defined* [4.0]. Width of each block's MLP relative to ``dim_model``.
        dropout: *Base-defined* [0.0]. Dropout in attention and MLPs.
        final_layer_init: *Base-defined* [gaussian]. Init of the final AdaLN layer: ``gaussian`` (the
            paper's choice) or ``zero`` (DiT's).
        lowdim_hidden_dim: *Base-defined* [256]. Hidden width of each vector modality's MLP encoder.
        lowdim_embed_dim: *Base-defined* [64]. Output width of each vector modality's MLP encoder.
        resize_shape: *Base-defined* [(96, 96), the paper's image size]. (H, W) bound on every
            camera: a camera taller than H is resized to height H, one wider than W to width W
            (bilinear, antialiased), each side independently; a camera within the bound is left as
            it is (never upsampled). So a 480x640 camera is read at 96x96 and a 96x96 or 64x64 one
            unchanged. The preprocessor resizes (its first step after the device move), so training,
            ``lerobot-eval`` and ``lerobot-rollout`` feed the networks the same tensors, and the
            policy's ``input_features`` record each camera at its resized shape. The bound also sets
            the block-wise residual's size: its patch is the whole resized image (3 x H x W x
            ``dim_model`` weights a camera). To keep a camera's native resolution, give its size
            (``--policy.resize_shape=[480,640]``).
        crop_ratio: *Base-defined* [1.0: no crop]. In (0, 1]: crop every camera to ``int(h *
            crop_ratio) x int(w * crop_ratio)`` of its resized ``(h, w)`` (LeRobot diffusion's
            convention), i.e. sets ``crop_shape``; the cameras must then share one resized shape.
        crop_shape: *Base-defined* [None: no crop]. (H, W) random crop in training, centre crop in
            evaluation, for every camera, of the resized image (it must fit within every camera's
            resized shape). In the residual phase None means the base's.
        num_train_timesteps: *Base-defined* [100]. DDPM training steps.
        num_inference_steps: Sampling steps of a chunk (``sampler``), in [1, ``num_train_timesteps``].
        sampler: How a chunk is sampled from the trained model (training is the same for all):
            ``ddim`` [default], ``dpm_solver`` (DPM-Solver++ 2M) or ``unipc`` (UniPC), the last two
            diffusers' multistep schedulers, close to DDIM's chunks in fewer steps (``samplers``).
            Every composition and real-time chunking work with each; saved with the checkpoint and
            overridable at ``lerobot-eval``/``lerobot-rollout`` time (``--policy.sampler=``).
        inference_quantization: ``none`` [default] or ``int8``: when the policy is loaded for
            inference (``from_pretrained`` without a training run's dataset statistics:
            ``lerobot-eval``, ``lerobot-rollout``, the policy server), the Linear layers of its
            denoising networks run with int8 weights (torch.ao dynamic quantisation, per output
            channel) while sampling; the float32 weights stay the parameters, so training, the
            optimizer and saved checkpoints never see int8 (``quantization``). CPU only, float32
            ``dtype``, no ``compile_model``.
        int8_scope: Which denoising networks ``int8`` rounds: ``base`` [default], the base network
            only, the residuals kept float32 (int8 can otherwise erase what a small residual adds;
            ``docs/inference.md``), or ``all``, every network the denoising loop runs.
        beta_schedule: *Base-defined* [squaredcos_cap_v2]. diffusers' beta schedule name.
        beta_start: *Base-defined* [0.0001]. First beta of a linear schedule.
        beta_end: *Base-defined* [0.02]. Last beta of a linear schedule.
        clip_sample: *Base-defined* [True]. Clip denoised samples to ``clip_sample_range``.
        clip_sample_range: *Base-defined* [1.0]. The clipping bound.
        use_ema: Keep an exponential moving average of the trained weights for evaluation and saving.
        ema_decay: The EMA's maximum decay.
        ema_power: The EMA warm-up power (diffusers' ``EMAModel``).
        optimizer_lr: AdamW learning rate (paper: 1e-4).
        optimizer_betas: AdamW betas.
        optimizer_eps: AdamW epsilon.
        optimizer_weight_decay: AdamW weight decay (paper: 1e-3).
        optimizer_grad_clip_norm: Gradient-norm clip.
        scheduler_name: diffusers' learning-rate schedule.
        scheduler_warmup_steps: Learning-rate warm-up steps.
        dtype: Compute precision: ``float32``, or mixed precision ``bfloat16`` (CPU and CUDA) or
            ``float16`` (CUDA). Weights, the EMA and the optimizer state stay float32; the networks
            run under ``torch.autocast`` (``lerobot-train`` maps this field to accelerate's mixed
            precision). ``--policy.use_amp=true`` with ``float32`` selects the device's autocast
            dtype (bfloat16 on CPU, float16 on CUDA). bfloat16 pays off on CPUs with AMX or
            AVX-512-BF16 and on recent GPUs; elsewhere it is emulated and slower.
        compile_model: Compile the denoising step of ``predict_action_chunk`` with ``torch.compile``
            (CUDA graphs on a GPU); the first chunk then pays the compile time. Set by
            ``lerobot-rollout --use_torch_compile``.
        on_deprioritized_failure: What the composed policy does when a *de-prioritised* input fails
            at inference (missing, NaN/inf, an image constant over all its pixels, or an image
            frozen for ``frozen_input_steps`` observations): ``base`` [default] acts on the base
            alone for that chunk (the base is a complete policy on the prioritised inputs, the
            one input it was trained without is the one that failed), logged once per episode with
            the key and the reason and counted; ``error`` raises naming the key; ``ignore`` acts on
            the input as it is, as a jointly conditioned policy must (the paper's FDP; what
            benchmarks use). A failed *prioritised* input raises in every mode when it is missing
            or NaN/inf (there is nothing to fall back to). Not read in the base phase.
        residual_scale: Inference weight of the residual: 1.0 [default] the composition as trained,
            0.0 the base alone, in between an interpolation (block-wise: the zero-layer outputs are
            scaled; output/PoCo: the residual's noise; cfg: the guidance term, 0 giving the
            prioritised-only condition).
        frozen_input_steps: A de-prioritised camera whose frames stay bit-identical for this many
            consecutive observations counts as failed (a frozen driver); None [default] disables the
            check. For a real camera (sensor noise: no two frames are identical) 30 is 3 s at 10 Hz.
            Off by default because simulators render identical frames whenever nothing in view moves,
            and LeRobot's vector envs replay a finished episode's last frame until the whole batch
            ends, so in simulation it flags healthy cameras (how many chunks: docs/evaluation.md).
        constant_input_check: When a de-prioritised camera's frame that is one value per channel over
            all its pixels counts as failed: ``unseen`` [default] unless the policy was trained on
            constant frames of those values (a uniform backdrop, a dark scene, a tactile pad with no
            contact; recorded per camera during training, see ``input_health.ConstantFrames``);
            ``any`` always (checkpoints saved before the record existed behave so under ``unseen``);
            ``off`` never.
        rtc_config: LeRobot's real-time chunking settings (``execution_horizon``,
            ``prefix_attention_schedule``), set by ``lerobot-rollout --inference.type=rtc`` from its
            ``--inference.rtc.*`` flags; None (the default) guides with ``RTCConfig()``'s values
            whenever ``predict_action_chunk`` is given a previous chunk. ``max_guidance_weight`` is
            not used: the inpainting of ``chunk_inpainting`` has no guidance weight.
    """

    # Horizons.
    n_obs_steps: int | None = None
    horizon: int | None = None
    n_action_steps: int = 8

    normalization_mapping: dict[str, NormalizationMode] | None = None

    # Factorisation.
    priority: str = "prop>*"
    phase: str = "base"
    composition: str = "blockwise"
    zero_layer: str = "conv"
    base_path: str | None = None
    base_source: str | None = None
    base_selection: str = "last"
    poco_weight: float = 0.1
    cfg_drop_prob: float = 0.2
    cfg_weight: float = 0.1

    # DiT backbone.
    dim_model: int | None = None
    n_layers: int | None = None
    n_heads: int | None = None
    mlp_ratio: float | None = None
    dropout: float | None = None
    final_layer_init: str | None = None

    # Observation encoders: one untrained ResNet-18 per camera, one MLP per vector feature. Cameras
    # are resized (to at most resize_shape), then cropped (crop_ratio or crop_shape).
    resize_shape: tuple[int, int] | None = None
    crop_ratio: float | None = None
    crop_shape: tuple[int, int] | None = None
    lowdim_hidden_dim: int | None = None
    lowdim_embed_dim: int | None = None

    # Noise schedule: DDPM for training, DDIM (or DPM-Solver++ / UniPC) for sampling (diffusers); int8 inference.
    num_train_timesteps: int | None = None
    num_inference_steps: int = 8
    sampler: str = "ddim"
    inference_quantization: str = "none"
    int8_scope: str = "base"
    beta_schedule: str | None = None
    beta_start: float | None = None
    beta_end: float | None = None
    clip_sample: bool | None = None
    clip_sample_range: float | None = None

    # Exponential moving average of the trained weights, used for evaluation and saving.
    use_ema: bool = True
    ema_decay: float = 0.9999
    ema_power: float = 0.75

    # Optimisation.
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500

    # Precision and speed.
    dtype: str = "float32"
    compile_model: bool = False

    # Deployment: a failed de-prioritised input, the residual's weight.
    on_deprioritized_failure: str = "base"
    residual_scale: float = 1.0
    frozen_input_steps: int | None = None
    constant_input_check: str = "unseen"

    # Real-time chunking (lerobot-rollout --inference.type=rtc).
    rtc_config: RTCConfig | None = None

    def __post_init__(self):
        """Validates; reads no file. The residual phase's base-defined fields are filled later.

        A ``ValueError`` is logged as well as raised: draccus, which parses the CLIs' flags, reports
        any ``ValueError`` of a config's constructor as "Couldn't instantiate class FDPConfig using
        the given arguments" and drops its message."""
        try:
            self._validate()
        except ValueError as error:
            logger.error("%s", error)
            raise
        install_lerobot_fixes()  # an FDP run: LeRobot 0.6.1's data path gets lerobot_fdp.datasets' fixes

    def _validate(self) -> None:
        super().__post_init__()
        self._base_adopted = False
        _check_choice("phase", self.phase, PHASES)
        _check_choice("composition", self.composition, COMPOSITIONS)
        _check_choice("zero_layer", self.zero_layer, ZERO_LAYERS)
        _check_choice("base_selection", self.base_selection, BASE_SELECTIONS)
        _check_choice("on_deprioritized_failure", self.on_deprioritized_failure, ON_DEPRIORITIZED_FAILURE)
        _check_choice("constant_input_check", self.constant_input_check, CONSTANT_CHECKS)
        if not (isinstance(self.residual_scale, numbers.Real) and math.isfinite(self.residual_scale)
                and self.residual_scale >= 0):
            raise ValueError(f"--policy.residual_scale={self.residual_scale} must be a finite number >= 0.")
        if self.frozen_input_steps is not None and (
            not isinstance(self.frozen_input_steps, numbers.Integral) or self.frozen_input_steps < 2
        ):
            raise ValueError(
                f"--policy.frozen_input_steps={self.frozen_input_steps} must be an integer >= 2, or null to disable."
            )
        if self.final_layer_init is not None:
            _check_choice("final_layer_init", self.final_layer_init, FINAL_LAYER_INITS)
        self._check_precision()
        self._check_inference()
        split_priority(self.priority)  # syntax only: the keys are checked against the features later
        if not 0.0 <= self.cfg_drop_prob < 1.0:
            raise ValueError(f"--policy.cfg_drop_prob={self.cfg_drop_prob} must be in [0, 1).")
        self._check_image_options()
        if self.phase == "residual":
            if self.base_path is None and self.base_source is None:
                raise ValueError("phase=residual needs --policy.base_path=<base checkpoint dir, run dir or hub id>.")
            if self.base_path is None:  # a saved residual checkpoint: it may predate later base fields
                for name in ADDED_AFTER_V0_1:
                    if getattr(self, name) is None:
                        setattr(self, name, copy.deepcopy(BASE_DEFAULTS[name]))
            if self.base_path is None and self.needs_base_architecture:
                raise ValueError(
                    "This residual-phase config has no base_path, so its base-defined fields must be set: "
                    + ", ".join(name for name in BASE_DEFAULTS if getattr(self, name) is None)
                )
        else:
            if self.base_path is not None:
                raise ValueError(f"--policy.base_path is read in the residual phase only; phase={self.phase}.")
            for name, default in BASE_DEFAULTS.items():
                if getattr(self, name) is None:
                    setattr(self, name, copy.deepcopy(default))
        if not self.needs_base_architecture:
            self.check_architecture()

    def _check_image_options(self) -> None:
        """``resize_shape`` and ``crop_shape``: two positive integers (H, W); ``crop_ratio`` in (0, 1]."""
        for name in ("resize_shape", "crop_shape"):
            value = getattr(self, name)
            if value is None:
                continue
            if (
                isinstance(value, (str, bytes))
                or not hasattr(value, "__len__")
                or len(value) != 2
                or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v > 0 for v in value)
            ):
                shown = list(value) if isinstance(value, (tuple, list)) else value
                raise ValueError(
                    f"--policy.{name}={shown} must be two positive integers (height, width), "
                    f"e.g. --policy.{name}=[96,96]."
                )
            setattr(self, name, tuple(int(v) for v in value))
        if self.crop_ratio is not None and not 0.0 < self.crop_ratio <= 1.0:
            raise ValueError(f"--policy.crop_ratio={self.crop_ratio} must be in (0, 1] (1.0: no crop).")

    def _check_precision(self) -> None:
        """``dtype`` against the device; ``use_amp`` (LeRobot's switch) selects the autocast default."""
        _check_choice("dtype", self.dtype, DTYPES)
        device_type = torch.device(self.device).type
        if self.use_amp and self.dtype == "float32":
            self.dtype = str(torch.get_autocast_dtype(device_type)).removeprefix("torch.")
        if self.dtype == "float16" and device_type != "cuda":
            raise ValueError(
                f"--policy.dtype=float16 runs on CUDA only (--policy.device={self.device}); "
                "use --policy.dtype=bfloat16 or float32."
            )

    def _check_inference(self) -> None:
        """``sampler``, ``num_inference_steps`` (its upper bound, ``num_train_timesteps``, is checked
        with the architecture) and ``inference_quantization`` against the device and precision."""
        _check_choice("sampler", self.sampler, SAMPLERS)
        _check_choice("inference_quantization", self.inference_quantization, QUANTIZATIONS)
        _check_choice("int8_scope", self.int8_scope, INT8_SCOPES)
        check_num_inference_steps(self.num_inference_steps)  # the upper bound: check_architecture
        if self.inference_quantization == "int8":
            quantization.check_int8_settings(self.device, self.dtype, self.compile_model)

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)

    # --- derived ----------------------------------------------------------------------------

    @property
    def needs_base_architecture(self) -> bool:
        """True while base-defined fields wait for the base checkpoint (residual phase)."""
        return any(getattr(self, name) is None for name in BASE_DEFAULTS)

    def adopt_base_architecture(self) -> None:
        """Residual phase: fill the base-defined fields from the base checkpoint and check those set
        explicitly against it (reads the checkpoint once; see ``base_checkpoint.adopt_architecture``)."""
        if self.phase == "residual" and self.base_path is not None and not self._base_adopted:
            base_checkpoint.adopt_architecture(self)
            self._base_adopted = True
            self.check_architecture()

    def check_architecture(self) -> None:
        check_num_inference_steps(self.num_inference_steps, self.num_train_timesteps)
        if self.n_obs_steps < 1:
            raise ValueError(f"--policy.n_obs_steps={self.n_obs_steps} must be >= 1 (the current observation).")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"--policy.n_action_steps={self.n_action_steps} must be <= horizon - n_obs_steps + 1 "
                f"= {self.horizon - self.n_obs_steps + 1}."
            )
        if self.dim_model % self.n_heads:
            raise ValueError(f"--policy.dim_model={self.dim_model} must be divisible by n_heads={self.n_heads}.")

    def resolve_image_shapes(self) -> None:
        """The cameras as the networks read them: each camera feature of ``input_features`` takes
        its resized shape (``resized_shape``; the preprocessor resizes the frames to it), and
        ``crop_ratio < 1`` sets ``crop_shape``. Takes the base's architecture first in the residual
        phase. Idempotent: run when the policy and when its processors are built."""
        self.adopt_base_architecture()
        if not self.input_features:
            return
        features, cameras = {}, {}
        for key, feature in self.input_features.items():
            if feature.type is FeatureType.VISUAL:
                if len(feature.shape) != 3:
                    raise ValueError(f"Camera '{key}' has shape {tuple(feature.shape)}; expected (channels, H, W).")
                channels, height, width = feature.shape
                cameras[key] = resized_shape((height, width), self.resize_shape)
                feature = PolicyFeature(FeatureType.VISUAL, (channels, *cameras[key]))
            features[key] = feature
        self.input_features = features
        if self.crop_ratio is None or self.crop_ratio >= 1.0 or not cameras:
            return
        if len(set(cameras.values())) > 1:
            raise ValueError(
                f"--policy.crop_ratio={self.crop_ratio} crops every camera alike, but after resize_shape="
                f"{list(self.resize_shape)} they differ: {cameras}; set --policy.crop_shape instead."
            )
        height, width = next(iter(cameras.values()))
        derived = (max(1, int(height * self.crop_ratio)), max(1, int(width * self.crop_ratio)))
        if self.crop_shape is None:
            self.crop_shape = derived
        elif tuple(self.crop_shape) != derived:
            raise ValueError(
                f"--policy.crop_shape={list(self.crop_shape)} disagrees with --policy.crop_ratio={self.crop_ratio} "
                f"of the resized {height}x{width} cameras ({list(derived)}); set one of them."
            )

    @property
    def resolved_priority(self) -> ModalityPriority:
        return parse_priority(self.priority, self.input_features or {})

    @property
    def base_keys(self) -> tuple[str, ...]:
        """Input keys of the base (cfg: of the one model, all modalities)."""
        priority = self.resolved_priority
        return priority.all_keys if self.phase == "cfg" else priority.prioritized

    @property
    def n_residual_levels(self) -> int:
        """Residual networks the policy holds: one per priority group after the first in the residual
        phase (the last one trained, the others frozen), none otherwise."""
        return len(self.resolved_priority.groups) - 1 if self.phase == "residual" else 0

    @property
    def used_keys(self) -> tuple[str, ...]:
        """Input keys the policy reads (and a checkpoint of it holds weights and statistics for):
        the prioritised group for a base, every group otherwise."""
        priority = self.resolved_priority
        return priority.prioritized if self.phase == "base" else priority.all_keys

    # --- LeRobot contract -------------------------------------------------------------------

    @property
    def observation_delta_indices(self) -> list[int]:
        self.adopt_base_architecture()  # the dataset window depends on the base's n_obs_steps
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        self.adopt_base_architecture()  # ... and horizon
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def drop_n_last_frames(self) -> int:
        """Frames at each episode's end that lerobot-train's sampler skips (mostly padded chunks)."""
        self.adopt_base_architecture()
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

    def self_contained(self, base_source: str | None) -> FDPConfig:
        """This config as a checkpoint saves it once the base's weights live in the policy
        (``base_source``, the checkpoint they came from; None: no base loaded): ``base_path`` cleared and
        ``base_source`` recorded, so that loading the checkpoint needs no other file. A copy: ``self``
        stays as built."""
        if base_source is None:
            return self
        saved = copy.copy(self)
        saved.base_path, saved.base_source = None, base_source
        return saved

    def validate_features(self) -> None:
        """Resolve the priority against the features (and, in the residual phase, take the base's
        architecture); raises before any training step."""
        if self.action_feature is None:
            raise ValueError("FDP needs an 'action' output feature.")
        self.resolve_image_shapes()  # takes the base's architecture first
        priority = self.resolved_priority
        if self.phase != "base" and len(priority.groups) < 2:
            raise ValueError(
                f"phase={self.phase} needs two priority groups (e.g. 'prop>vision'); got '{self.priority}'."
            )
        chained = len(priority.groups) > 2
        if chained and (self.phase == "cfg" or (self.phase == "residual" and self.composition == "poco")):
            method = "phase=cfg" if self.phase == "cfg" else "composition=poco"
            raise ValueError(
                f"--policy.priority='{self.priority}' has {len(priority.groups)} groups, but {method} composes "
                "two (prioritised>rest); chained priorities take --policy.composition=blockwise or output."
            )
        for key in priority.all_keys:
            shape = tuple(self.input_features[key].shape)
            if key in self.image_features and self.crop_shape is not None:
                if any(c > s for c, s in zip(self.crop_shape, shape[1:], strict=True)):
                    raise ValueError(
                        f"--policy.crop_shape={list(self.crop_shape)} is larger than '{key}' of shape {shape} "
                        f"(after --policy.resize_shape={list(self.resize_shape)})."
                    )


def resized_shape(shape: tuple[int, int], bound: tuple[int, int] | None) -> tuple[int, int]:
    """A camera's (H, W) after ``resize_shape``: each side capped at the bound's (no upsampling)."""
    if bound is None:
        return tuple(shape)
    return min(shape[0], bound[0]), min(shape[1], bound[1])


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"--policy.{name}='{value}' is not one of {', '.join(choices)}.")
