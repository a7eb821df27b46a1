"""Choosing the base checkpoint by its loss on held-out episodes.

During the base phase, ``lerobot-train --dataset.eval_split=0.1 --eval_steps=N --save_freq=N``
evaluates the denoising loss on held-out episodes before each checkpoint; the policy records it
and writes ``validation.json`` next to the checkpoint's weights. The residual phase, given
``--policy.base_path=<base run dir> --policy.base_selection=validation``, takes the checkpoint with
the lowest recorded loss (the paper's ablation found this best).

The recorded loss is the mean over the held-out frames, each scored with noise and a timestep that
depend only on the frame (its dataset ``index``), never on the batch it falls in, the round, or the
process that scores it: every checkpoint is compared on identical draws, and a run with several
processes (accelerate shards the held-out set and pads the last shard with repeated frames) records
the same value as one process (frames are gathered across processes and counted once).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

VALIDATION_FILE = "validation.json"
VALIDATION_SEED = 0
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

# A held-out frame: (dataset index in a multi-dataset, frame index); a batch without frame indices
# gets ("batch", process rank, batch number, position) keys instead.
FrameKey = tuple


def keyed_generator(*key: int) -> torch.Generator:
    """A CPU generator seeded by a tuple of non-negative integers (mixed by numpy's SeedSequence, so
    neighbouring keys give unrelated streams)."""
    seed = int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, dtype=np.uint64)[0])
    return torch.Generator().manual_seed(seed)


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


def frame_validation_draws(actions: Tensor, num_train_timesteps: int, keys: list[tuple[int, int]]):
    """Noise (B, H, A) and timesteps (B,) of held-out frames, each a function of the frame alone.

    The noise comes from a generator keyed by the frame; the timestep is the frame index's place in
    the golden-ratio sequence, so any run of consecutive frames (an episode) covers the schedule
    evenly, as ``validation_draws`` does within a batch.
    """
    noise = torch.stack(
        [torch.randn(actions.shape[1:], generator=keyed_generator(VALIDATION_SEED, *key)) for key in keys]
    )
    frames = torch.tensor([key[-1] for key in keys], dtype=torch.float64)
    timesteps = ((frames * _GOLDEN + 0.5) % 1.0 * num_train_timesteps).long().clamp(max=num_train_timesteps - 1)
    return noise.to(device=actions.device, dtype=actions.dtype), timesteps.to(actions.device)


def validation_draws(actions: Tensor, num_train_timesteps: int, batch_index: int) -> tuple[Tensor, Tensor]:
    """Noise (B, H, A) and timesteps (B,) for the ``batch_index``-th held-out batch of a round, for
    batches that carry no frame ``index`` (``frame_validation_draws`` is used when they do).

    Every round (every checkpoint) scores the same held-out frames with the same noise, at timesteps
    spread evenly over the schedule, so checkpoints are compared on identical draws: with a held-out
    set of one or two episodes, fresh random draws per round make the choice mostly noise.
    """
    generator = torch.Generator().manual_seed(VALIDATION_SEED + batch_index)
    noise = torch.randn(actions.shape, generator=generator).to(device=actions.device, dtype=actions.dtype)
    size = actions.shape[0]
    offset = torch.rand((), generator=generator)
    timesteps = ((torch.arange(size) + offset) * num_train_timesteps / size).long()
    order = torch.randperm(size, generator=generator)  # decorrelate timestep from frame order
    return noise, timesteps[order].clamp(max=num_train_timesteps - 1).to(actions.device)


def _distributed() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


class ValidationLoss:
    """The losses of one evaluation round (eval-mode ``forward`` calls), per held-out frame; closing
    the round gathers them from every process (a collective: every rank closes the round), counts a
    frame seen twice (accelerate's padding) once, and averages."""

    def __init__(self):
        self._losses: dict[FrameKey, float] = {}
        self._count = 0
        self.last: float | None = None

    def add(self, losses: Tensor, keys: list[tuple[int, int]] | None = None) -> None:
        """``losses``: (B,) per-sample losses of one batch; ``keys``: its frames (``frame_keys``)."""
        values = losses.detach().float().reshape(-1).tolist()
        if keys is None:
            rank = torch.distributed.get_rank() if _distributed() else 0
            keys = [("batch", rank, self._count, position) for position in range(len(values))]
        for key, value in zip(keys, values, strict=True):
            self._losses.setdefault(tuple(key), value)
        self._count += 1

    @property
    def batches(self) -> int:
        """Held-out batches scored so far in the current round."""
        return self._count

    def close_round(self) -> None:
        if not self._count:
            return
        losses = self._losses
        if _distributed() and torch.distributed.get_world_size() > 1:
            gathered = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(gathered, losses)  # every rank runs the same evaluation round
            losses = {}
            for part in gathered:
                for key, value in part.items():
                    losses.setdefault(key, value)
        self.last = math.fsum(losses.values()) / len(losses)  # exactly rounded: independent of the order
        self._losses, self._count = {}, 0


def write_validation_loss(directory: Path, loss: float) -> None:
    (Path(directory) / VALIDATION_FILE).write_text(json.dumps({"validation_loss": loss}))


def best_checkpoint(run_dir: str) -> Path:
    """The ``pretrained_model`` folder with the lowest validation loss in a lerobot-train run
    (its output dir or its ``checkpoints`` dir); logs the chosen step and loss."""
    root = Path(run_dir).expanduser()
    checkpoints = root / "checkpoints" if (root / "checkpoints").is_dir() else root
    scored = []
    for path in sorted(checkpoints.glob(f"*/pretrained_model/{VALIDATION_FILE}")):
        if path.parent.parent.is_symlink():  # "last" points at one of the numbered steps
            continue
        scored.append((json.loads(path.read_text())["validation_loss"], path.parent))
    if not scored:
        raise FileNotFoundError(
            f"No {VALIDATION_FILE} under '{checkpoints}/*/pretrained_model'. Train the base with "
            "--dataset.eval_split=0.1 --eval_steps=N --save_freq=N so that each checkpoint is validated."
        )
    loss, chosen = min(scored, key=lambda item: item[0])
    message = (
        f"FDP base selection: step {chosen.parent.name} has the lowest validation loss {loss:.6f} "
        f"({len(scored)} checkpoints: "
        + ", ".join(f"{p.parent.name}={value:.4f}" for value, p in scored)
        + ")"
    )
    logging.info(message)
    print(message, flush=True)
    return chosen
