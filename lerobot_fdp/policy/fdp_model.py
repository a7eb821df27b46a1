"""FDPModel: the networks of a Factorized Diffusion Policy, their noise schedule, sampling and loss.

Shapes: ``B`` batch, ``T = n_obs_steps``, ``H = horizon``, ``A`` action dim, ``D`` model width.

The base DiT ``eps_theta(x_t, y^{1:k}, t)`` reads the prioritised inputs; in the residual phase each
residual level ``eps_phi`` reads every group up to its own, the base and the lower levels frozen. How
they compose into one prediction is the ``composition`` (``compositions.py``), chosen once from the
config. ``FDPPolicy`` is LeRobot's adapter over this module (queues, inputs, files).
"""

from __future__ import annotations

from contextlib import nullcontext

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers import DDPMScheduler
from torch import Tensor, nn

from lerobot_fdp.nn.conditional_dit import ConditionalDiT
from lerobot_fdp.policy.chunk_inpainting import ChunkPrefix
from lerobot_fdp.policy.compositions import Context, make_composition
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.inference_weights import InferenceWeights
from lerobot_fdp.policy.samplers import make_sampler


class FDPModel(nn.Module):
    """``base`` (``ConditionalDiT``), ``frozen_residuals`` (levels 1 .. n-2 of an n-group priority,
    trained by earlier runs) and ``residual`` (the level this run trains), composed by
    ``composition``; ``noise_scheduler`` (DDPM, training) and ``sampler`` (``--policy.sampler``)."""

    def __init__(self, config: FDPConfig):
        super().__init__()
        self.config = config
        self.composition = make_composition(config)
        features, action_dim = config.input_features, config.action_feature.shape[0]
        self.base = ConditionalDiT(
            {key: features[key] for key in config.base_keys}, action_dim, config, droppable=self.composition.droppable
        )
        # Residual levels 1 .. n-1 of an n-group priority: the last is trained, the others are frozen.
        priority = config.resolved_priority
        levels = [
            self.composition.level({key: features[key] for key in keys}, action_dim, config)
            for keys in priority.levels[1 : config.n_residual_levels + 1]
        ]
        self.frozen_residuals = nn.ModuleList(levels[:-1])
        self.residual = levels[-1] if levels else None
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
        # The layers an inference load samples with in place of the float32 ones: int8 copies
        # (quantization.Int8Inference) or reduced-precision ones (inference_weights), else None.
        self.inference_weights: InferenceWeights | None = None
        self._compiled_noise = None

    # --- the networks -----------------------------------------------------------------------

    @property
    def residual_levels(self) -> list[nn.Module]:
        """The residual networks, lowest level first: the frozen ones, then the trained one."""
        return [*self.frozen_residuals, self.residual] if self.residual is not None else []

    @property
    def frozen(self) -> list[nn.Module]:
        """The networks this run does not train: with a residual, the base and the lower levels."""
        return [self.base, self.frozen_residuals] if self.residual is not None else []

    def freeze(self) -> None:
        """Freeze ``frozen`` (no gradients, always in eval mode)."""
        for network in self.frozen:
            network.requires_grad_(False)
            network.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        for network in self.frozen:
            network.eval()
        return self

    # --- noise prediction -------------------------------------------------------------------

    def encode(self, observations: dict[str, Tensor]) -> Context:
        """The observation encodings of one chunk, computed once (``compositions.Context``)."""
        return self.composition.context(self, observations)

    def noise(self, x: Tensor, t: Tensor, context: Context, modulations: dict | None = None,
              residual_weight: Tensor | None = None) -> Tensor:
        """The composed noise prediction (B, H, A) at timesteps ``t`` (B,). ``modulations``: this step's
        precomputed AdaLN modulations (``step_modulations``), else computed here. ``residual_weight``
        (B, L): each level's weight per sample (``FDPPolicy.residual_weight``); None is weight 1."""
        return self.composition.noise(self, x, t, context, modulations, residual_weight)

    def prioritised_noise(self, x: Tensor, t: Tensor, context: Context) -> Tensor:
        """``eps_theta`` on the prioritised inputs alone (B, H, A), for the diagnostics."""
        return self.composition.prioritised_noise(self, x, t, context)

    def step_modulations(self, context: Context) -> list[dict]:
        """Per sampling step, the AdaLN modulations fixed within a chunk, for all steps in one batch."""
        return self.composition.modulations(self, context, self.sampler.timesteps.to(context[0].device))

    # --- sampling and the loss --------------------------------------------------------------

    def sample(self, observations: dict[str, Tensor], noise: Tensor | None = None, prefix: ChunkPrefix | None = None,
               residual_weight: Tensor | None = None) -> Tensor:
        """A whole chunk (B, H, A) by the sampler over the composed prediction, from ``noise`` (B, H, A)
        or fresh noise. With a ``prefix``, each step's prediction is pulled towards it
        (``ChunkPrefix.guide``). The encodings and the modulations fixed within the chunk are computed
        once. The chunk stays float32; the networks run in ``dtype``, in eval mode with the layers of
        ``inference_weights`` where it is set (int8, or weights stored in ``dtype``)."""
        copies = self.inference_weights
        with copies.swapped(self) if copies is not None and not self.training else nullcontext():
            with self.autocast():
                context = self.encode(observations)
                step_modulations = self.step_modulations(context)
            batch = context[0].shape[0]
            shape = (batch, self.config.horizon, self.config.action_feature.shape[0])
            x = noise if noise is not None else torch.randn(shape, device=context[0].device)
            denoise = self._denoiser()
            for t, modulations in zip(self.sampler.timesteps, step_modulations, strict=True):
                timesteps = torch.full((batch,), int(t), dtype=torch.long, device=x.device)
                with self.autocast():
                    eps = denoise(x, timesteps, context, modulations, residual_weight).float()  # (B, H, A)
                if prefix is not None:
                    eps = prefix.guide(eps, x, self.sampler.alphas_cumprod[int(t)].to(x.device))
                x = self.sampler.step(eps, t, x).prev_sample  # (B, H, A), float32
        return x

    def loss(self, actions: Tensor, observations: dict[str, Tensor], noise: Tensor, timesteps: Tensor,
             uniforms: Tensor | None = None) -> Tensor:
        """Per-sample denoising loss (B,) of ``actions`` (B, H, A) noised with ``noise`` at ``timesteps``
        (B,); ``uniforms`` (B,): CFG's drop draws (else the global RNG)."""
        noisy_actions = self.noise_scheduler.add_noise(actions, noise, timesteps)  # (B, H, A)
        with self.autocast():
            predicted = self.composition.training_noise(self, noisy_actions, timesteps, observations, uniforms)
        return F.mse_loss(predicted.float(), noise, reduction="none").mean(dim=(1, 2))  # (B,)

    def _denoiser(self):
        """``noise``, compiled once with ``torch.compile`` when ``compile_model`` is set (CUDA graphs on
        a GPU)."""
        if not self.config.compile_model:
            return self.noise
        if self._compiled_noise is None:
            mode = "reduce-overhead" if self.config.device.startswith("cuda") else None
            self._compiled_noise = torch.compile(self.noise, mode=mode, dynamic=False)
        return self._compiled_noise

    def autocast(self):
        """Mixed precision in ``config.dtype`` (a no-op for float32). Inside lerobot-train, accelerate's
        autocast for the same dtype is already active and this nests as a no-op."""
        if self.config.dtype == "float32":
            return nullcontext()
        return torch.autocast(next(self.parameters()).device.type, dtype=self.config.torch_dtype)
