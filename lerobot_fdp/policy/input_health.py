"""Failed de-prioritised inputs at deployment: detect them per sample, so that FDP can act on its base.

The base ``eps_theta(x_t, y^{1:k}, t)`` is a complete policy on the prioritised inputs; when one of the
de-prioritised inputs ``y^{k+1:M}`` fails (a camera unplugged or returning nothing), the composed
policy would act on garbage, while the base never read that input. ``InputMonitor`` decides, per
sample of a batch and per chunk, whether a de-prioritised input has failed, and why:

- ``missing``: the key is absent from the batch;
- ``non-finite``: NaN or inf anywhere in the observation window;
- ``constant``: an image whose every channel is one value over all its pixels (a black frame, a
  driver's blank buffer) in any frame of the window;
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
from torch import Tensor

logger = logging.getLogger(__name__)

MISSING, NON_FINITE, CONSTANT, FROZEN = "missing", "non-finite", "constant", "frozen"


@dataclass
class Failures:
    """A chunk's verdict: ``failed`` (B,) bool, any de-prioritised input failed in that sample;
    ``reasons``: {key: reason} for the keys that failed in at least one sample, ``samples``: {key:
    (B,) bool} the samples in which each of them failed."""

    failed: Tensor
    reasons: dict[str, str] = field(default_factory=dict)
    samples: dict[str, Tensor] = field(default_factory=dict)


class InputMonitor:
    """Per-sample failure detection for ``keys`` (the de-prioritised inputs); ``image_keys`` among
    them are also checked for constant and frozen frames. ``fallback``: what the policy acts on
    instead, as the logs say it."""

    def __init__(self, keys, image_keys, frozen_steps: int | None, fallback: str = "the base alone"):
        self.keys = tuple(keys)
        self.fallback = fallback
        self.image_keys = tuple(key for key in self.keys if key in set(image_keys))
        self.frozen_steps = frozen_steps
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
        reasons, samples = {}, {}
        for key in self.keys:
            x = observations.get(key)
            if x is None:
                reason, bad = MISSING, torch.ones_like(failed)
            else:
                reason, bad = self._failure_of(key, x)
            if bool(bad.any()):
                failed |= bad
                reasons[key], samples[key] = reason, bad
        return Failures(failed, reasons, samples)

    def _failure_of(self, key: str, x: Tensor) -> tuple[str | None, Tensor]:
        """The first failure found in ``x`` (B, T, ...) and the (B,) samples it affects."""
        non_finite = ~torch.isfinite(x).flatten(1).all(dim=1)
        if bool(non_finite.any()):
            return NON_FINITE, non_finite
        if key in self.image_keys:
            pixels = x.flatten(-2)  # (B, T, C, H*W)
            constant = (pixels.amax(dim=-1) == pixels.amin(dim=-1)).all(dim=-1).any(dim=-1)  # (B,)
            if bool(constant.any()):
                return CONSTANT, constant
            same_for = self._same_for.get(key)
            if self.frozen_steps is not None and same_for is not None and same_for.shape[0] == x.shape[0]:
                frozen = same_for >= self.frozen_steps
                if bool(frozen.any()):
                    return FROZEN, frozen
        return None, torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)

    def record(self, failures: Failures, fell_back: bool) -> None:
        """Count a chunk (per sample) and log each new (key, reason) of this episode once."""
        n_failed = int(failures.failed.sum())
        for counter in (self.episode, self.total):
            counter["chunks"] += failures.failed.numel()
            counter["fallback_chunks"] += n_failed if fell_back else 0
            for key, reason in failures.reasons.items():
                counter[f"{key}: {reason}"] += 1
        if failures.reasons and not self._total_logged_at_exit:
            # The totals at exit, e.g. of lerobot-eval (no reset follows its last episode); the counter,
            # not the monitor: the policy is gone by then.
            atexit.register(_log_total, self.total, self.fallback)
            self._total_logged_at_exit = True
        for key, reason in failures.reasons.items():
            if (key, reason) not in self._logged:
                self._logged.add((key, reason))
                action = f"acting on {self.fallback} for those samples" if fell_back else "acting on it as it is"
                logger.warning("FDP: de-prioritised input '%s' failed (%s) in %d of %d samples: %s.",
                               key, reason, n_failed, failures.failed.numel(), action)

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
