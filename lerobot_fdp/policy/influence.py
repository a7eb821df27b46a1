"""How much an FDP chunk leans on each input: the diagnostics of ``lerobot-fdp-inspect``.

For one sampled chunk (the same initial noise as the executed one):

- ``eps_base`` / ``eps_residual``: the mean over the DDIM steps of ``||eps_theta||`` and of
  ``||eps_composed - eps_theta||`` (the residual's share: for the block-wise composition the
  composed prediction minus the base's alone; for CFG the guidance term), each the L2 norm over the
  whole (horizon, action) noise, along the composed sampling trajectory;
- ``ablation[key]``: for each de-prioritised input, the mean per-step L2 change of the executed
  actions (normalised action space) when that input is replaced by its dataset mean, all else and
  the noise equal.

The residual's weight is the one the chunk acted with (``--policy.residual_scale``, 0 for samples
that fell back to the base).
"""

from __future__ import annotations

import torch
from lerobot.configs import NormalizationMode
from torch import Tensor

MIN_MAX_EPS = 1e-8  # LeRobot's NormalizerProcessorStep


def normalised_mean(stats: dict[str, Tensor], mode: NormalizationMode) -> Tensor:
    """The dataset mean of a feature as the policy sees it after LeRobot's normaliser."""
    mean = torch.as_tensor(stats["mean"], dtype=torch.float32)
    if mode is NormalizationMode.MEAN_STD:
        return torch.zeros_like(mean)
    if mode is NormalizationMode.MIN_MAX:
        low, high = (torch.as_tensor(stats[k], dtype=torch.float32) for k in ("min", "max"))
        return (mean - low) / (high - low + MIN_MAX_EPS) * 2 - 1
    return mean


@torch.no_grad()
def chunk_influence(policy, observations: dict[str, Tensor], noise: Tensor, means: dict[str, Tensor]) -> dict:
    """Diagnostics of one chunk for a batch of one. ``observations``: ``policy.prepare_observations`` of
    the window; ``noise`` (1, H, A) the chunk's initial noise; ``means``: {de-prioritised key: its
    normalised dataset mean, broadcastable to one frame}."""
    config, model = policy.config, policy.model
    start, stop = config.n_obs_steps - 1, config.n_obs_steps - 1 + config.n_action_steps
    weight, observations = policy.residual_weight(observations)  # residual_scale, a fallback: as acted
    context = model.encode(observations)
    x, base_norms, residual_norms = noise.clone(), [], []
    for t in model.sampler.timesteps:
        timesteps = torch.full((x.shape[0],), int(t), dtype=torch.long, device=x.device)
        eps = model.noise(x, timesteps, context, residual_weight=weight).float()  # (1, H, A)
        # the base on the prioritised inputs alone (a base: eps itself; cfg: the prioritised-only condition)
        eps_base = model.prioritised_noise(x, timesteps, context).float()
        base_norms.append(float(eps_base.norm()))
        residual_norms.append(float((eps - eps_base).norm()))
        x = model.sampler.step(eps, t, x).prev_sample
    # The chunk as the policy samples it (its batched per-chunk modulations), for a like-for-like ablation.
    actions = model.sample(observations, noise.clone(), residual_weight=weight)[:, start:stop]
    ablation = {}
    for key, mean in means.items():
        ablated = dict(observations)
        ablated[key] = mean.to(observations[key]).expand_as(observations[key])
        changed = model.sample(ablated, noise.clone(), residual_weight=weight)[:, start:stop]
        ablation[key] = float((changed - actions).norm(dim=-1).mean())
    return {
        "eps_base": sum(base_norms) / len(base_norms),
        "eps_residual": sum(residual_norms) / len(residual_norms),
        "ablation": ablation,
        "actions": actions[0].tolist(),
    }
