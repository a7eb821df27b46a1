"""Choosing the base checkpoint by its loss on held-out episodes.

During the base phase, ``lerobot-train --dataset.eval_split=0.1 --eval_steps=N --save_freq=N``
evaluates the denoising loss on held-out episodes before each checkpoint (the same noise and
timesteps for every checkpoint, so they are compared on identical draws); the policy records it
and writes ``validation.json`` next to the checkpoint's weights. The residual phase, given
``--policy.base_path=<base run dir> --policy.base_selection=validation``, takes the checkpoint with
the lowest recorded loss (the paper's ablation found this best).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch
from torch import Tensor

VALIDATION_FILE = "validation.json"
VALIDATION_SEED = 0


def validation_draws(actions: Tensor, num_train_timesteps: int, batch_index: int) -> tuple[Tensor, Tensor]:
    """Noise (B, H, A) and timesteps (B,) for the ``batch_index``-th held-out batch of a round.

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


class ValidationLoss:
    """Mean of the losses of one evaluation round (eval-mode ``forward`` calls), reduced over
    processes when training is distributed."""

    def __init__(self):
        self._sum: Tensor | None = None
        self._count = 0
        self.last: float | None = None

    def add(self, loss: Tensor) -> None:
        loss = loss.detach().float()
        self._sum = loss if self._sum is None else self._sum + loss
        self._count += 1

    @property
    def batches(self) -> int:
        """Held-out batches scored so far in the current round."""
        return self._count

    def close_round(self) -> None:
        if self._sum is None:
            return
        total = torch.stack([self._sum, torch.tensor(float(self._count), device=self._sum.device)])
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(total)  # every rank runs the same evaluation round
        self.last = (total[0] / total[1]).item()
        self._sum, self._count = None, 0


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
