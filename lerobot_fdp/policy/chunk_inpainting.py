"""Real-time chunking for a DDIM policy: the new chunk inpaints the unexecuted rest of the previous one.

``lerobot-rollout --inference.type=rtc`` samples the next chunk while the robot still executes the
current one. When the new chunk arrives, its first ``inference_delay`` actions are already in the past
(the robot executed the previous chunk's instead), and the next few should continue the previous plan
rather than jump to an independently sampled one. LeRobot passes what is left of the previous chunk
(``prev_chunk_left_over``, in the policy's normalised action space) and the delay.

Method: at every DDIM step the predicted clean chunk ``x0 = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t)`` is
pulled towards the left-over, ``x0 <- x0 + W (y - x0)``, and the step continues with the noise that this
``x0`` implies. With ``W = 1`` this is the range/null-space decomposition of DDNM for the inpainting
operator (Wang, Yu and Zhang, "Zero-Shot Image Restoration Using Denoising Diffusion Null-Space Model",
ICLR 2023), applied at each step as in RePaint (Lugmayr et al., CVPR 2022) so that the later denoising
steps make the free part of the chunk consistent with the fixed part. ``W`` is the soft prefix mask of
real-time chunking (Black, Galliker and Levine, "Real-Time Execution of Action Chunking Flow Policies",
2025): 1 for the ``inference_delay`` actions that are already committed, decaying to 0 at the
execution horizon (LeRobot's ``RTCProcessor.get_prefix_weights``, ``--inference.rtc.
prefix_attention_schedule``), 0 after. Unlike RTC's guidance through the denoiser's Jacobian it needs
no backward pass, so it costs nothing on a CPU; DDIM's last step lands on ``x0`` (``a = 1``), so the
committed actions equal the left-over up to float rounding and the sampler's clipping.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from torch import Tensor

from lerobot_fdp.policy.samplers import implied_eps, predicted_x0


@dataclass
class ChunkPrefix:
    """The inpainting target of one chunk: ``target`` (B, H, A) and ``weights`` (1, H, 1) over the
    whole sampled horizon (zero outside the guided positions)."""

    target: Tensor
    weights: Tensor

    def guide(self, eps: Tensor, x: Tensor, alpha_cumprod: Tensor) -> Tensor:
        """The noise prediction whose implied clean chunk is pulled towards the target.
        eps, x: (B, H, A); alpha_cumprod: the step's scalar cumulative alpha."""
        x0 = predicted_x0(eps, x, alpha_cumprod)  # (B, H, A)
        x0 = x0 + self.weights * (self.target - x0)
        return implied_eps(x0, x, alpha_cumprod)  # (B, H, A)


def chunk_prefix(
    prev_chunk_left_over: Tensor | None,
    inference_delay: int | None,
    rtc_config: RTCConfig | None,
    *,
    batch: int,
    horizon: int,
    action_dim: int,
    start: int,
    chunk_length: int,
) -> ChunkPrefix | None:
    """The inpainting target for a chunk returned as ``sampled[:, start : start + chunk_length]``.

    ``prev_chunk_left_over``: (L, A) or (B, L, A); LeRobot's RTC engine right-pads it with zero rows
    to the execution horizon, and trailing all-zero rows are taken for that padding (not guided).
    Returns None when there is nothing to continue (no left-over, or only padding)."""
    if prev_chunk_left_over is None or prev_chunk_left_over.numel() == 0:
        return None
    left_over = prev_chunk_left_over.float()
    if left_over.ndim == 2:
        left_over = left_over.unsqueeze(0)  # (1, L, A)
    if left_over.ndim != 3 or left_over.shape[2] != action_dim:
        raise ValueError(
            f"prev_chunk_left_over has shape {tuple(prev_chunk_left_over.shape)}; expected (L, {action_dim}) "
            f"or (B, L, {action_dim})."
        )
    nonzero_rows = left_over.abs().amax(dim=(0, 2)) > 0  # (L,)
    length = int(nonzero_rows.nonzero().max()) + 1 if bool(nonzero_rows.any()) else 0
    length = min(length, chunk_length)
    if length == 0:
        return None
    config = rtc_config if rtc_config is not None else RTCConfig()
    execution_horizon = min(config.execution_horizon, length)
    delay = max(0, min(int(inference_delay or 0), execution_horizon))
    weights = torch.zeros(horizon)
    # Over the returned chunk: 1 for the committed actions, the schedule's decay to the horizon, then 0.
    chunk_weights = RTCProcessor(config).get_prefix_weights(delay, execution_horizon, chunk_length)
    weights[start : start + chunk_length] = chunk_weights
    weights[start + length :] = 0  # nothing to continue beyond the left-over
    target = torch.zeros(left_over.shape[0], horizon, left_over.shape[2])
    target[:, start : start + length] = left_over[:, :length]
    target = target.expand(batch, -1, -1) if target.shape[0] == 1 else target
    if target.shape[0] != batch:
        raise ValueError(f"prev_chunk_left_over holds {left_over.shape[0]} chunks for a batch of {batch}.")
    device = prev_chunk_left_over.device
    return ChunkPrefix(target.to(device), weights.view(1, horizon, 1).to(device))
