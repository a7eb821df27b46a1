"""The sampler of a chunk (``--policy.sampler``): DDIM, DPM-Solver++ or UniPC over the same trained model.

Training is unchanged (DDPM, epsilon prediction); any of these samplers integrates the same noise
prediction. ``ddim`` is the scheduler FDP has always used (``DDIMScheduler.from_config`` of the training
scheduler, ``set_timesteps(num_inference_steps)``), called as before. ``dpm_solver`` (DPM-Solver++ 2M,
Lu et al. 2022) and ``unipc`` (UniPC-bh2, Zhao et al. 2023) are diffusers' multistep schedulers,
which reach DDIM's quality in fewer steps; three small additions fit them to FDP's sampling loop:

- timesteps from the last timestep with some signal left down to 0 (``chunk_timesteps``);
- a multistep scheduler keeps a history of its last predictions; it restarts whenever it is given a
  chunk's first timestep, so that the same object samples chunk after chunk (``policy.sampler.step``
  in a plain loop over ``policy.sampler.timesteps``, as for DDIM);
- every sampler clips as DDIM does (``clip_x0``). DDIM (``clip_sample``, diffusers'
  ``use_clipped_model_output=False``, as in Chi et al.'s and LeRobot's diffusion policies) steps
  from the clipped clean chunk ``clip(x0)`` along the network's *raw* noise prediction:
  ``x_prev = sqrt(a_prev) clip(x0) + sqrt(1 - a_prev) eps``. The multistep schedulers read only
  ``x0`` (computed from the sample and ``eps``), so each is handed the same pair: the raw ``eps``
  and the sample moved to where it implies ``clip(x0)``,
  ``x_t + sqrt(a_t) (clip(x0) - x0)``; a first-order step from there is exactly DDIM's. Re-deriving
  the noise from ``clip(x0)`` instead (``use_clipped_model_output=True``, diffusers' thresholding of
  the multistep solvers) is another sampler: where ``x0`` leaves the range it ends elsewhere. DDIM's
  clip moves the sample at every step, whatever the step size, so where the clipped dynamics are not
  smooth higher-order steps need not track DDIM's (docs/inference.md).

Both predict ``x0`` with ``a_t = alphas_cumprod[t]`` and end on ``x0`` (``final_sigmas_type="zero"``),
so real-time chunking's inpainting (``chunk_inpainting``, which rewrites the noise prediction the
same way, with ``predicted_x0`` and ``implied_eps``) works with every sampler, and the committed
actions equal the previous chunk's left-over.
"""

from __future__ import annotations

import numbers

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler, UniPCMultistepScheduler
from torch import Tensor

SAMPLERS = ("ddim", "dpm_solver", "unipc")
# The multistep samplers start at the last timestep with at least this much signal (chunk_timesteps).
MIN_ALPHA_CUMPROD = 0.02


def predicted_x0(eps: Tensor, x: Tensor, alpha_cumprod: Tensor) -> Tensor:
    """The clean chunk that the noise prediction ``eps`` implies at the sample ``x`` (epsilon
    parameterisation, ``a = alpha_cumprod``): ``x0 = (x_t - sqrt(1 - a) eps) / sqrt(a)``.
    eps, x: (B, H, A); alpha_cumprod: the step's scalar cumulative alpha. Returns (B, H, A).
    The inverse of :func:`implied_eps`."""
    return (x - (1 - alpha_cumprod).sqrt() * eps) / alpha_cumprod.sqrt()


def implied_eps(x0: Tensor, x: Tensor, alpha_cumprod: Tensor) -> Tensor:
    """The noise prediction that implies the clean chunk ``x0`` at the sample ``x``:
    ``eps = (x_t - sqrt(a) x0) / sqrt(1 - a)`` (``a = alpha_cumprod``, below 1). x0, x: (B, H, A).
    The inverse of :func:`predicted_x0`."""
    return (x - alpha_cumprod.sqrt() * x0) / (1 - alpha_cumprod).sqrt()


def clip_x0(eps: Tensor, x: Tensor, alpha_cumprod: Tensor, clip_range: float) -> Tensor:
    """DDIM's clipping rule as a sample for a solver that reads ``x0`` from (sample, ``eps``): ``x`` moved by
    ``sqrt(a_t) (clip(x0) - x0)``, so that with the raw ``eps`` it implies the clipped clean chunk.
    eps, x: (B, H, A); alpha_cumprod: the step's scalar cumulative alpha. Returns (B, H, A)."""
    x0 = predicted_x0(eps, x, alpha_cumprod)  # (B, H, A)
    return x + alpha_cumprod.sqrt() * (x0.clamp(-clip_range, clip_range) - x0)  # (B, H, A)


def chunk_timesteps(alphas_cumprod: Tensor, num_inference_steps: int) -> np.ndarray:
    """The multistep samplers' timesteps, (n,) decreasing to 0 from ``t_max``, the last training
    timestep whose ``alphas_cumprod`` is at least ``MIN_ALPHA_CUMPROD`` (``T - 1`` for more steps
    than that leaves): time-quadratic (``t_max (1 - i / (n - 1))^2``, DPM-Solver's
    ``time_quadratic`` skip type) while its rounded steps are distinct (n <= 14 for FDP's schedule),
    else evenly spaced.

    The last network call is at ``t = 0`` and the last step goes from there to ``x0``; diffusers'
    spacings stop at ``t >= T / n`` and return that step's ``x0`` estimate, a posterior mean, instead.
    The first is ``t_max`` (89 of FDP's 100-step cosine schedule), not ``T - 1``: there
    (``alphas_cumprod`` 2.4e-7) the ``x0`` estimate multiplies the network's noise error by 2000, and
    the multistep solvers carry that estimate into every later step. How far each spacing (this one,
    diffusers' ``linspace``, time-quadratic from ``T - 1``) lands from the exact 100-step DDIM chunk on
    a Gaussian target: docs/inference.md (``tests/test_samplers.py``)."""
    alphas_cumprod, n = np.asarray(alphas_cumprod.double()), num_inference_steps
    t_max = int(np.flatnonzero(alphas_cumprod >= MIN_ALPHA_CUMPROD).max())
    if n > t_max + 1:  # more steps than timesteps from t_max: every one from T - 1 on
        t_max = len(alphas_cumprod) - 1
    quadratic = np.round(t_max * np.linspace(1, 0, n) ** 2).astype(np.int64)
    if n == 1 or np.all(np.diff(quadratic) < 0):
        return quadratic
    return np.linspace(t_max, 0, n).round().astype(np.int64)


class _ChunkSampling:
    """What a diffusers multistep scheduler needs to sample chunks like DDIM: ``chunk_timesteps``, a
    restart at the first one, and ``x0`` clipped (``clip_range``; None: no clipping)."""

    clip_range: float | None = None

    def set_timesteps(self, num_inference_steps: int, device=None, **kwargs) -> None:
        """diffusers' own reset, then ``chunk_timesteps``."""
        super().set_timesteps(num_inference_steps, device=device, **kwargs)
        timesteps = chunk_timesteps(self.alphas_cumprod, num_inference_steps)
        alphas_cumprod = self.alphas_cumprod.double().numpy()[timesteps]
        sigmas = np.append(((1 - alphas_cumprod) / alphas_cumprod) ** 0.5, 0.0)  # the last step lands on x0
        self.sigmas = torch.from_numpy(sigmas).to(torch.float32)
        self.timesteps = torch.from_numpy(timesteps).to(device=device)
        self.num_inference_steps = len(timesteps)

    clip_shift: Tensor | float = 0.0  # this step's move of the sample (clip_x0 - sample)

    def step(self, model_output: Tensor, timestep, sample: Tensor, *args, **kwargs):
        kwargs.pop("generator", None)  # both are deterministic (LeRobot's diffusion passes one; UniPC takes none)
        if int(timestep) == int(self.timesteps[0]):  # a new chunk: forget the previous one's history
            self.set_timesteps(self.num_inference_steps)
        self.clip_shift = 0.0
        if self.clip_range is not None:
            alpha_cumprod = self.alphas_cumprod[int(timestep)].to(device=sample.device, dtype=sample.dtype)
            clipped = clip_x0(model_output, sample, alpha_cumprod, self.clip_range)
            sample, self.clip_shift = clipped, clipped - sample
        return super().step(model_output, timestep, sample, *args, **kwargs)


class DPMSolverChunkScheduler(_ChunkSampling, DPMSolverMultistepScheduler):
    """DPM-Solver++ (2M, multistep) sampling one chunk per timestep sweep (``_ChunkSampling``)."""


class UniPCChunkScheduler(_ChunkSampling, UniPCMultistepScheduler):
    """UniPC (bh2 predictor-corrector) sampling one chunk per timestep sweep (``_ChunkSampling``).

    UniPC's corrector replaces the sample it is given by one recomputed from the previous step's, so
    the clipping's move of the sample (``clip_shift``) is applied to the corrected sample too."""

    def multistep_uni_c_bh_update(self, *args, **kwargs) -> Tensor:
        return super().multistep_uni_c_bh_update(*args, **kwargs) + self.clip_shift


def check_num_inference_steps(num_inference_steps, num_train_timesteps: int | None = None) -> None:
    """Raise ValueError naming ``--policy.num_inference_steps`` unless it is an integer >= 1 and, where
    ``num_train_timesteps`` is known (None: not yet, as in a residual phase before its base is read), at
    most that: a sampler takes at most one step per training timestep. ``FDPConfig`` runs it at config
    parse and again once ``num_train_timesteps`` is known; ``make_sampler`` for direct callers."""
    if isinstance(num_inference_steps, bool) or not isinstance(num_inference_steps, numbers.Integral) or (
        num_inference_steps < 1
    ):
        raise ValueError(
            f"--policy.num_inference_steps={num_inference_steps} must be an integer >= 1 "
            "(and at most num_train_timesteps)."
        )
    if num_train_timesteps is not None and num_inference_steps > num_train_timesteps:
        raise ValueError(
            f"--policy.num_inference_steps={num_inference_steps} must be at most num_train_timesteps="
            f"{num_train_timesteps}: a sampler takes at most one step per training timestep."
        )


def make_sampler(sampler: str, noise_scheduler: DDPMScheduler, num_inference_steps: int):
    """The scheduler that samples a chunk in ``num_inference_steps`` steps over ``noise_scheduler``'s
    (the training DDPM's) noise schedule. ``ddim``: exactly FDP's DDIM scheduler as before."""
    if sampler not in SAMPLERS:
        raise ValueError(f"--policy.sampler='{sampler}' is not one of {', '.join(SAMPLERS)}.")
    train_steps = noise_scheduler.config.num_train_timesteps
    check_num_inference_steps(num_inference_steps, train_steps)
    if sampler == "ddim":
        scheduler = DDIMScheduler.from_config(noise_scheduler.config)
        scheduler.set_timesteps(num_inference_steps)
        return scheduler
    config = noise_scheduler.config
    common = {
        "num_train_timesteps": train_steps,
        "beta_start": config.beta_start,
        "beta_end": config.beta_end,
        "beta_schedule": config.beta_schedule,
        "prediction_type": config.prediction_type,
        "solver_order": 2,
        "lower_order_final": True,  # first order on the last steps: stable in few steps
        "final_sigmas_type": "zero",  # the last step lands on x0
    }
    if sampler == "dpm_solver":
        scheduler = DPMSolverChunkScheduler(algorithm_type="dpmsolver++", **common)
    else:
        scheduler = UniPCChunkScheduler(predict_x0=True, solver_type="bh2", **common)
    scheduler.clip_range = float(config.clip_sample_range) if config.clip_sample else None
    scheduler.set_timesteps(num_inference_steps)
    return scheduler

