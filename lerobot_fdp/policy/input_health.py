"""Failed de-prioritised inputs at deployment: detect them per sample, so that FDP can act on its base.

The base ``eps_theta(x_t, y^{1:k}, t)`` is a complete policy on the prioritised inputs; when one of the
de-prioritised inputs ``y^{k+1:M}`` fails (a camera unplugged or returning nothing), the composed
policy would act on garbage, while the base never read that input. ``InputMonitor`` decides, per
sample of a batch and per chunk, whether a de-prioritised input has failed, and every reason why:

- ``missing``: the key is absent from the batch;
- ``non-finite``: NaN or inf anywhere in the observation window;
- ``constant``: an image whose every channel is one value over all its pixels (a black frame, a
  driver's blank buffer) in any frame of the window, *unless the policy was trained on frames like
  it*: ``ConstantFrames`` records, during training, the constant frames each de-prioritised camera
  showed (a uniform backdrop, a dark scene, a tactile pad with no contact) and their per-channel
  values, and a constant frame whose every channel lies within the trained range (``CONSTANT_MARGIN``
  in the policy's normalised units around it) is a legitimate input. ``--policy.constant_input_check``:
  ``unseen`` [default] that rule, ``any`` every constant frame, ``off`` none.
- ``frozen``: an image bit-identical for ``frozen_steps`` consecutive observations.

It also keeps the counts that are logged: chunks sampled and chunks acted on the base alone, per
episode (``reset`` closes one) and in total, and the (key, reason) pairs already logged this episode.
"""

from __future__ import annotations

import atexit
import logging
from collections import Counter
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

logger = logging.getLogger(__name__)

MISSING, NON_FINITE, CONSTANT, FROZEN = "missing", "non-finite", "constant", "frozen"
CONSTANT_CHECKS = ("unseen", "any", "off")
# A constant frame within this distance (normalised units: ~3/255 of intensity under ImageNet's
# statistics) of the range of the constant frames seen in training counts as one of them.
CONSTANT_MARGIN = 0.05


@dataclass
class Failures:
    """A chunk's verdict: ``failed`` (B,) bool, any de-prioritised input failed in that sample;
    ``samples``: {key: (B,) bool} the samples in which each key failed, for the keys that failed in
    at least one; ``reasons``: {key: {reason: (B,) bool}}, every reason found, per sample."""

    failed: Tensor
    samples: dict[str, Tensor] = field(default_factory=dict)
    reasons: dict[str, dict[str, Tensor]] = field(default_factory=dict)

    def first(self) -> tuple[str, str] | None:
        """The first (key, reason) found, for an error message."""
        for key, reasons in self.reasons.items():
            return key, ", ".join(reasons)
        return None


def _frame_extremes(x: Tensor) -> tuple[Tensor, Tensor]:
    """Per-channel min and max over the pixels of images (..., C, H, W): two (..., C) tensors."""
    pixels = x.flatten(-2)
    return pixels.amin(dim=-1), pixels.amax(dim=-1)


class ConstantFrames(nn.Module):
    """What each de-prioritised camera showed in training that a failed camera also shows: frames
    constant over all their pixels, per channel. Buffers (saved with the weights) per key ``i``:
    ``seen_i`` () 1 once such a frame was trained on, ``low_i``/``high_i`` (C,) the per-channel range of
    their values. Recorded on the frames the networks read (normalised, cropped), shared between
    processes after each optimizer step (``sync``); a checkpoint saved before this existed has none
    (every constant frame then counts as failed, as it did)."""

    def __init__(self, image_shapes: dict[str, tuple[int, ...]]):
        super().__init__()
        self.keys = tuple(image_shapes)
        for i, key in enumerate(self.keys):
            channels = image_shapes[key][0]
            self.register_buffer(f"seen_{i}", torch.zeros(()))
            self.register_buffer(f"low_{i}", torch.full((channels,), float("inf")))
            self.register_buffer(f"high_{i}", torch.full((channels,), float("-inf")))

    def _buffers_of(self, i: int) -> tuple[Tensor, Tensor, Tensor]:
        return getattr(self, f"seen_{i}"), getattr(self, f"low_{i}"), getattr(self, f"high_{i}")

    @torch.no_grad()
    def record(self, observations: dict[str, Tensor | None]) -> None:
        """Fold one training batch's frames {key: (B, T, C, H, W)} into the record."""
        for i, key in enumerate(self.keys):
            x = observations.get(key)
            if x is None:
                continue
            low, high = _frame_extremes(x.detach().float())  # (B, T, C)
            constant = (low == high).all(dim=-1)  # (B, T)
            if not bool(constant.any()):
                continue
            values = low[constant]  # (N, C)
            seen, lo, hi = self._buffers_of(i)
            seen.fill_(1.0)
            torch.minimum(lo, values.amin(dim=0), out=lo)
            torch.maximum(hi, values.amax(dim=0), out=hi)

    @torch.no_grad()
    def sync(self) -> None:
        """Make every process's record the union of all of theirs (a collective: call on every rank)."""
        if not self.keys or not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return
        if torch.distributed.get_world_size() < 2:
            return
        parts = [t for i in range(len(self.keys)) for t in self._buffers_of(i)]
        packed = torch.cat([parts[k].reshape(-1) * (-1 if k % 3 == 1 else 1) for k in range(len(parts))])
        torch.distributed.all_reduce(packed, op=torch.distributed.ReduceOp.MAX)  # low as -max(-low)
        offset = 0
        for k, part in enumerate(parts):
            values = packed[offset : offset + part.numel()].reshape(part.shape)
            part.copy_(-values if k % 3 == 1 else values)
            offset += part.numel()

    def trained_on(self, key: str, values: Tensor) -> Tensor:
        """Whether constant frames of per-channel ``values`` (..., C) are like those trained on: (...) bool."""
        if key not in self.keys:
            return torch.zeros(values.shape[:-1], dtype=torch.bool, device=values.device)
        seen, low, high = self._buffers_of(self.keys.index(key))
        inside = (values >= low - CONSTANT_MARGIN) & (values <= high + CONSTANT_MARGIN)
        return inside.all(dim=-1) & bool(seen > 0)


class InputMonitor:
    """Per-sample failure detection for ``keys`` (the de-prioritised inputs); ``image_keys`` among
    them are also checked for constant and frozen frames. ``fallback``: what the policy acts on
    instead, as the logs say it. ``constant_check``: ``CONSTANT_CHECKS``; under ``unseen`` the
    constant frames of ``constant_frames`` (set by the policy) are not failures."""

    def __init__(self, keys, image_keys, frozen_steps: int | None, fallback: str = "the base alone",
                 constant_check: str = "unseen"):
        self.keys = tuple(keys)
        self.fallback = fallback
        self.image_keys = tuple(key for key in self.keys if key in set(image_keys))
        self.frozen_steps = frozen_steps
        self.constant_check = constant_check
        self.constant_frames: ConstantFrames | None = None
        self.total = Counter()  # "chunks", "fallback_chunks", and per "key: reason"
        self._total_logged_at_exit = False
        self.reset()

    def reset(self) -> None:
        """Start a new episode: log the finished one's fallbacks, forget the frame history."""
        if getattr(self, "episode", None) and self.episode["fallback_chunks"]:
            logger.warning("FDP fallback: %s", self.summary(self.episode, self.fallback))
        self.episode = Counter()
        self._logged: set[tuple[str, str]] = set()
        self._last_frame: dict[str, Tensor] = {}
        self._same_for: dict[str, Tensor] = {}  # key -> (B,) consecutive identical observations

    def observe(self, frame: dict[str, Tensor]) -> None:
        """Count, per sample, how long each de-prioritised camera has repeated the same frame.
        ``frame``: one observation, {key: (B, C, H, W)} (keys absent are skipped)."""
        if self.frozen_steps is None:
            return
        for key in self.image_keys:
            image = frame.get(key)
            if image is None:
                continue
            last = self._last_frame.get(key)
            if last is None or last.shape != image.shape:
                same = torch.ones(image.shape[0], dtype=torch.long, device=image.device)
            else:
                unchanged = (image == last).flatten(1).all(dim=1)  # (B,)
                same = torch.where(unchanged, self._same_for[key] + 1, torch.ones_like(self._same_for[key]))
            self._last_frame[key], self._same_for[key] = image.detach().clone(), same

    def check(self, observations: dict[str, Tensor | None], batch_size: int, device) -> Failures:
        """The failures of one chunk's window: ``observations`` {key: (B, T, ...) or None if missing}."""
        failed = torch.zeros(batch_size, dtype=torch.bool, device=device)
        samples, reasons = {}, {}
        for key in self.keys:
            x = observations.get(key)
            found = {MISSING: torch.ones_like(failed)} if x is None else self._failures_of(key, x)
            if found:
                bad = torch.stack(list(found.values())).any(dim=0)  # (B,)
                failed |= bad
                samples[key], reasons[key] = bad, found
        return Failures(failed, samples, reasons)

    def _failures_of(self, key: str, x: Tensor) -> dict[str, Tensor]:
        """Every failure found in ``x`` (B, T, ...): {reason: (B,) the samples it affects}."""
        found = {}
        finite = torch.isfinite(x)
        non_finite = ~finite.flatten(1).all(dim=1)
        if bool(non_finite.any()):
            found[NON_FINITE] = non_finite
        if key in self.image_keys:
            if self.constant_check != "off":
                low, high = _frame_extremes(x)  # (B, T, C)
                constant = (low == high).all(dim=-1) & finite.flatten(-3).all(dim=-1)  # (B, T)
                if self.constant_check == "unseen" and self.constant_frames is not None and bool(constant.any()):
                    constant &= ~self.constant_frames.trained_on(key, low)
                constant = constant.any(dim=-1)  # (B,)
                if bool(constant.any()):
                    found[CONSTANT] = constant
            same_for = self._same_for.get(key)
            if self.frozen_steps is not None and same_for is not None and same_for.shape[0] == x.shape[0]:
                frozen = same_for >= self.frozen_steps
                if bool(frozen.any()):
                    found[FROZEN] = frozen
        return found

    def record(self, failures: Failures, fell_back: bool) -> None:
        """Count a chunk (per sample) and log each new (key, reason) of this episode once."""
        n_failed = int(failures.failed.sum())
        for counter in (self.episode, self.total):
            counter["chunks"] += failures.failed.numel()
            counter["fallback_chunks"] += n_failed if fell_back else 0
            for key, reasons in failures.reasons.items():
                for reason, samples in reasons.items():
                    counter[f"{key}: {reason}"] += int(samples.sum())
        if failures.reasons and not self._total_logged_at_exit:
            # The totals at exit, e.g. of lerobot-eval (no reset follows its last episode); the counter,
            # not the monitor: the policy is gone by then.
            atexit.register(_log_total, self.total, self.fallback)
            self._total_logged_at_exit = True
        for key, reasons in failures.reasons.items():
            for reason, samples in reasons.items():
                if (key, reason) not in self._logged:
                    self._logged.add((key, reason))
                    action = f"acting on {self.fallback} for those samples" if fell_back else "acting on it as it is"
                    logger.warning("FDP: de-prioritised input '%s' failed (%s) in %d of %d samples: %s.",
                                   key, reason, int(samples.sum()), samples.numel(), action)

    @staticmethod
    def summary(counts: Counter, fallback: str = "the base alone") -> str:
        reasons = ", ".join(f"{name} x{n}" for name, n in counts.items() if ":" in name)
        return f"{counts['fallback_chunks']} of {counts['chunks']} chunks acted on {fallback} ({reasons or 'none'})"


def _log_total(total: Counter, fallback: str) -> None:
    raise_exceptions, logging.raiseExceptions = logging.raiseExceptions, False  # a handler may be closed by now
    try:
        logger.warning("FDP fallback total: %s", InputMonitor.summary(total, fallback))
    finally:
        logging.raiseExceptions = raise_exceptions
