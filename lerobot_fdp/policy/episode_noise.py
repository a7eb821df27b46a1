"""The initial noise of every chunk the policy samples, keyed by its episode and its place in it.

A chunk's noise (B, H, A) is never drawn from the global RNG: row ``i`` is the counter-based stream of
``draws`` keyed by ``(episode key of row i, chunk index)``, the chunk index counting the chunks sampled
since the last ``reset``. So an episode draws the same noise whatever the eval batch size and its place
in the batch, a run leaves the global RNG as it found it, and two settings (samplers, precisions) see
the same noise on the same episode, which pairs their outcomes episode by episode.

The episode key is
- the episode's env seed where the caller names it (:meth:`EpisodeNoise.expect` before ``reset``):
  ``lerobot-eval`` does for FDP policies (``rollout_seeds``, installed for FDP runs), and a deployment
  loop may;
- otherwise a digest of the episode's first observation (every input of that sample, its bytes), so
  that the async server and LeRobot's RTC rollout key their episodes too. Two episodes that start from
  bit-identical observations then draw identical noise: name their seeds if they must differ.

The initial noise is all the randomness of sampling: every sampler here is deterministic given it.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch
from torch import Tensor

from lerobot_fdp.policy.draws import hashed_keys, normals

SAMPLING_NOISE = 20  # the stream of a chunk's initial noise (training's streams are 0-11: draws.py)
_SEEDED, _OBSERVED = 0, 1  # what an episode key is derived from: a seed, or a first observation


def observation_digests(observations: dict[str, Tensor]) -> list[int]:
    """One 63-bit digest per sample of the bytes of every tensor in ``observations`` (keys in sorted
    order): the same for a sample at any batch size and position."""
    tensors = [(key, value.detach().cpu().contiguous()) for key, value in sorted(observations.items())
               if isinstance(value, Tensor)]
    batch = tensors[0][1].shape[0]
    digests = []
    for row in range(batch):
        digest = hashlib.blake2b(digest_size=8)
        for key, value in tensors:
            digest.update(key.encode())
            digest.update(value[row].numpy().tobytes())
        digests.append(int.from_bytes(digest.digest(), "little") >> 1)
    return digests


class EpisodeNoise:
    """The episode keys of the current batch of episodes and the number of chunks drawn in them."""

    def __init__(self):
        self._expected: list[int] | None = None
        self.keys: np.ndarray | None = None  # (B,) uint64, set at the first chunk after a reset
        self.chunks = 0

    def expect(self, seeds: list[int] | None) -> None:
        """The env seeds of the episodes the next ``reset`` starts, one per batch row (None: key each
        episode by its first observation)."""
        if seeds is not None and any(int(seed) < 0 for seed in seeds):
            raise ValueError(f"episode seeds must be non-negative integers, got {list(seeds)}")
        self._expected = None if seeds is None else [int(seed) for seed in seeds]

    def reset(self) -> None:
        """A new batch of episodes: its keys are the expected seeds, else its first observations'."""
        self.keys = None if self._expected is None else hashed_keys(_SEEDED, np.asarray(self._expected, np.uint64))
        self._expected = None
        self.chunks = 0

    def draw(self, observations: dict[str, Tensor], shape: tuple[int, int, int], device) -> Tensor:
        """The next chunk's initial noise (B, H, A), float32 on ``device``. ``observations``: this chunk's
        inputs, which key the episodes when no seeds were given (read at the first chunk only)."""
        batch = shape[0]
        if self.keys is None:
            self.keys = hashed_keys(_OBSERVED, np.asarray(observation_digests(observations), np.uint64))
        if self.keys.shape[0] != batch:
            raise ValueError(
                f"{self.keys.shape[0]} episodes were started but this chunk has {batch} samples: call "
                "policy.reset() when the batch of episodes changes"
            )
        noise = normals(hashed_keys(self.keys, self.chunks, SAMPLING_NOISE), shape[1] * shape[2])  # (B, H*A)
        self.chunks += 1
        return torch.from_numpy(noise).reshape(shape).to(device)
