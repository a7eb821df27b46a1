"""The random draws of a training or validation step, each a function of what it is drawn for.

A training step draws, per sample, the diffusion noise (H, A), the timestep and CFG's drop uniform,
and per camera one crop window for the batch. With the dataset's frame ``index`` in the batch (every
``lerobot-train`` batch) each sample's draws are keyed by ``(seed, step, dataset index, frame)`` and
the crop by ``(seed, step)``, never drawn from the global RNG: a frame gets the same draws whichever
process and batch position it lands in (so several processes train exactly what one process does with
the same global batch), a resumed run the uninterrupted run's, and LeRobot's data loader, which draws
from the global RNG when a run resumes, changes nothing.

Held-out frames are scored on draws keyed by the frame alone (``validation_draws``), the same in every
evaluation round, so checkpoints are compared on identical noise, timesteps and CFG drops.

The per-sample draws are vectorised over the batch: a counter-based generator (SplitMix64's
finaliser over a key hashed from the integers above and a counter; Steele, Lea & Flood 2014),
computed with numpy's wrapping ``uint64`` arithmetic on the CPU, normals by Box-Muller: one
vectorised pass per batch instead of one seeded ``torch.Generator`` per sample (what that saves:
docs/training.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

VALIDATION_SEED = 0
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_GAMMA = np.uint64(0x9E3779B97F4A7C15)  # SplitMix64's increment (2^64 / golden ratio)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11, _S40, _S8 = (np.uint64(s) for s in (30, 27, 31, 11, 40, 8))
_LOW24 = np.uint64((1 << 24) - 1)
# Streams: what a key is drawn for (the integer that separates two streams of the same frame).
CROP, NOISE, TIMESTEP, CFG_DROP = 0, 1, 2, 3
_VALIDATION_NOISE, _VALIDATION_CFG_DROP = 10, 11


def frame_keys(batch: dict) -> list[tuple[int, int]] | None:
    """``(dataset_index, index)`` of every sample of a LeRobot batch, or None without ``index``."""
    index = batch.get("index")
    if not isinstance(index, Tensor) or index.ndim > 1:
        return None
    frames = index.reshape(-1).tolist()
    datasets = batch.get("dataset_index")
    datasets = datasets.reshape(-1).tolist() if isinstance(datasets, Tensor) else [0] * len(frames)
    if len(datasets) != len(frames):
        return None
    return [(int(d), int(f)) for d, f in zip(datasets, frames, strict=True)]


def keyed_generator(*key: int) -> torch.Generator:
    """A CPU generator seeded by a tuple of non-negative integers (mixed by numpy's SeedSequence, so
    neighbouring keys give unrelated streams): one per step, for the crop windows."""
    seed = int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, dtype=np.uint64)[0])
    return torch.Generator().manual_seed(seed)


# --- the counter-based generator ------------------------------------------------------------------


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser, in place: a bijection of uint64 whose every output bit depends on every
    input bit."""
    z ^= z >> _S30
    z *= _M1
    z ^= z >> _S27
    z *= _M2
    z ^= z >> _S31
    return z


def hashed_keys(*words) -> np.ndarray:
    """One uint64 key per sample from integers (scalars or (B,) arrays, non-negative, < 2^64), each
    word folded in through the finaliser, so keys differing in any word are unrelated."""
    with np.errstate(over="ignore"):
        key = np.zeros(np.broadcast_shapes(*(np.shape(w) for w in words)), dtype=np.uint64)
        for word in words:
            key = _mix(key ^ _mix(np.asarray(word, dtype=np.uint64) + _GAMMA))
        return key


def _stream(keys: np.ndarray, n: int) -> np.ndarray:
    """(B, n) uint64: the ``n`` first outputs of each key's stream."""
    with np.errstate(over="ignore"):
        counters = np.arange(1, n + 1, dtype=np.uint64) * _GAMMA  # (n,)
        return _mix(keys[:, None] + counters[None, :])


def uniforms(keys: np.ndarray, n: int) -> np.ndarray:
    """(B, n) float64 uniforms in [0, 1): the ``n`` first outputs of each key's stream (53 bits each)."""
    return (_stream(keys, n) >> _S11).astype(np.float64) * (1.0 / (1 << 53))


def normals(keys: np.ndarray, n: int) -> np.ndarray:
    """(B, n) float32 standard normals: Box-Muller over two 24-bit uniforms per stream output (both
    normals of each pair used; the radius is at most 5.8, a tail of 1e-8 left out)."""
    pairs = (n + 1) // 2
    bits = _stream(keys, pairs)  # (B, pairs)
    scale = np.float32(1.0 / (1 << 24))
    u1 = (bits >> _S40).astype(np.float32)
    u1 *= scale  # [0, 1)
    u2 = ((bits >> _S8) & _LOW24).astype(np.float32)
    u2 *= np.float32(2.0 * np.pi) * scale  # the angle
    radius = np.log1p(-u1)  # log(1 - u1): finite
    radius *= -2.0
    np.sqrt(radius, out=radius)
    normal = np.empty((keys.shape[0], 2 * pairs), dtype=np.float32)
    np.multiply(radius, np.cos(u2), out=normal[:, :pairs])
    np.multiply(radius, np.sin(u2), out=normal[:, pairs:])
    return normal[:, :n]


def _frames(keys: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    array = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
    if (array < 0).any():
        raise ValueError("Frame keys must be non-negative (dataset index, frame index) pairs.")
    return array[:, 0], array[:, 1]


# --- the draws of a step ---------------------------------------------------------------------------


def training_draws(
    actions: Tensor, num_train_timesteps: int, seed: int, step: int, keys: list[tuple[int, int]]
) -> tuple[Tensor, Tensor, Tensor]:
    """Noise (B, H, A), timesteps (B,) in [0, num_train_timesteps) and CFG-drop uniforms (B,) of one
    training step, each sample's keyed by ``(seed, step, frame)``."""
    datasets, frames = _frames(keys)
    per_sample = int(np.prod(actions.shape[1:]))
    noise = normals(hashed_keys(seed, step, NOISE, datasets, frames), per_sample)
    steps = uniforms(hashed_keys(seed, step, TIMESTEP, datasets, frames), 1)[:, 0]
    drops = uniforms(hashed_keys(seed, step, CFG_DROP, datasets, frames), 1)[:, 0]
    timesteps = np.minimum((steps * num_train_timesteps).astype(np.int64), num_train_timesteps - 1)
    device = actions.device
    return (
        torch.from_numpy(noise).reshape(actions.shape).to(device=device, dtype=actions.dtype),
        torch.from_numpy(timesteps).to(device),
        torch.from_numpy(drops).float().to(device),
    )


def crop_generator(seed: int, step: int) -> torch.Generator:
    """The generator of one training step's crop windows (one per camera, drawn in key order)."""
    return keyed_generator(seed, step, CROP)


def validation_draws(
    actions: Tensor, num_train_timesteps: int, keys: list[tuple[int, int]] | None, batch_index: int = 0
) -> tuple[Tensor, Tensor, Tensor]:
    """Noise (B, H, A), timesteps (B,) and CFG-drop uniforms (B,) of held-out frames.

    With frame ``keys`` each draw is a function of the frame alone; the timestep is the frame index's
    place in the golden-ratio sequence, so any run of consecutive frames (an episode) covers the
    schedule evenly. Without them (a batch with no ``index``), the draws of the ``batch_index``-th
    batch of a round: the same in every round, timesteps spread evenly over the batch."""
    device, size = actions.device, actions.shape[0]
    if keys is None:
        generator = torch.Generator().manual_seed(VALIDATION_SEED + batch_index)
        noise = torch.randn(actions.shape, generator=generator)
        offset = torch.rand((), generator=generator)
        timesteps = ((torch.arange(size) + offset) * num_train_timesteps / size).long()
        order = torch.randperm(size, generator=generator)  # decorrelate timestep from frame order
        drops = torch.rand(size, generator=generator)
        timesteps = timesteps[order].clamp(max=num_train_timesteps - 1)
        return noise.to(device=device, dtype=actions.dtype), timesteps.to(device), drops.to(device)
    datasets, frames = _frames(keys)
    noise = normals(hashed_keys(VALIDATION_SEED, _VALIDATION_NOISE, datasets, frames), int(np.prod(actions.shape[1:])))
    drops = uniforms(hashed_keys(VALIDATION_SEED, _VALIDATION_CFG_DROP, datasets, frames), 1)[:, 0]
    place = (frames.astype(np.float64) * _GOLDEN + 0.5) % 1.0
    timesteps = np.minimum((place * num_train_timesteps).astype(np.int64), num_train_timesteps - 1)
    return (
        torch.from_numpy(noise).reshape(actions.shape).to(device=device, dtype=actions.dtype),
        torch.from_numpy(timesteps).to(device),
        torch.from_numpy(drops).float().to(device),
    )
