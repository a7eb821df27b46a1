"""Choosing the base checkpoint by its loss on held-out episodes.

During the base phase, ``lerobot-train --dataset.eval_split=0.1 --eval_steps=N --save_freq=M``
evaluates the denoising loss on held-out episodes every ``N`` steps (before the checkpoint of the
same step, in LeRobot's loop); the policy records each round with its step and writes
``validation.json`` next to a checkpoint's weights: the loss measured *at that checkpoint's step*
and every round so far (``history``, the finer curve when ``N`` < ``M``). A checkpoint saved at a
step with no round carries no loss of its own, so ``M`` must be a multiple of ``N``: the policy refuses
any other pair before the first training step. The residual phase, given
``--policy.base_path=<base run dir> --policy.base_selection=validation``, takes the checkpoint with
the lowest loss at its own step (the paper's ablation found this best).

The recorded loss is the mean over the held-out frames, each scored with noise and a timestep that
depend only on the frame (its dataset ``index``; ``draws.validation_draws``), never on the batch it
falls in, the round, or the process that scores it: every checkpoint is compared on identical draws,
and a run with several processes (accelerate shards the held-out set and pads the last shard with
repeated frames) records the same value as one process (frames are gathered across processes and
counted once).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import torch
from torch import Tensor

VALIDATION_FILE = "validation.json"

# A held-out frame: (dataset index in a multi-dataset, frame index); a batch without frame indices
# gets ("batch", process rank, batch number, position) keys instead.
FrameKey = tuple


def _distributed() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


class ValidationLoss:
    """The losses of one evaluation round (eval-mode ``forward`` calls), per held-out frame; closing
    the round gathers them from every process (a collective: every rank closes the round), counts a
    frame seen twice (accelerate's padding) once, and averages. ``history``: {training step: loss} of
    every closed round; ``last``: the newest round's loss."""

    def __init__(self):
        self._losses: dict[FrameKey, float] = {}
        self._count = 0
        self.history: dict[int, float] = {}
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

    def close_round(self, step: int | None = None) -> None:
        """Average the round; ``step``: the training step it was measured at (kept in ``history``)."""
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
        if step is not None:
            self.history[step] = self.last
        self._losses, self._count = {}, 0

    def at(self, step: int) -> float | None:
        """The loss measured at training step ``step``, or None if no round closed there."""
        return self.history.get(step)


def write_validation(directory: Path, step: int, loss: float | None, history: dict[int, float]) -> None:
    """``validation.json``: the loss at the checkpoint's own ``step`` (None if none was measured there)
    and every round so far."""
    record = {"validation_loss": loss, "step": step, "history": {str(k): v for k, v in sorted(history.items())}}
    (Path(directory) / VALIDATION_FILE).write_text(json.dumps(record))


def own_step_loss(path: Path) -> float | None:
    """The loss a ``validation.json`` records at its checkpoint's own step (files written before
    per-step records, with ``eval_steps == save_freq``, hold only that)."""
    return json.loads(Path(path).read_text()).get("validation_loss")


def check_validation_schedule(eval_steps: int | None, save_freq: int | None) -> None:
    """Refuse a ``lerobot-train`` schedule whose checkpoints cannot carry the loss of their own step."""
    if eval_steps and save_freq and save_freq % eval_steps:
        raise ValueError(
            f"--save_freq={save_freq} is not a multiple of --eval_steps={eval_steps}: a checkpoint would record "
            "a held-out loss measured at another step, and --policy.base_selection=validation would choose by it. "
            "Use --eval_steps=N --save_freq=k*N (N < save_freq validates more finely than it saves: each "
            "checkpoint's validation.json keeps the whole curve under 'history')."
        )


def best_checkpoint(run_dir: str) -> Path:
    """The ``pretrained_model`` folder with the lowest validation loss at its own step in a lerobot-train
    run (its output dir or its ``checkpoints`` dir); logs the chosen step and loss."""
    root = Path(run_dir).expanduser()
    checkpoints = root / "checkpoints" if (root / "checkpoints").is_dir() else root
    scored, unscored = [], []
    for path in sorted(checkpoints.glob(f"*/pretrained_model/{VALIDATION_FILE}")):
        if path.parent.parent.is_symlink():  # "last" points at one of the numbered steps
            continue
        loss = own_step_loss(path)
        (unscored if loss is None else scored).append((loss, path.parent))
    if not scored:
        raise FileNotFoundError(
            f"No checkpoint under '{checkpoints}/*/pretrained_model' records a {VALIDATION_FILE} loss at its own "
            "step. Train the base with --dataset.eval_split=0.1 --eval_steps=N --save_freq=k*N so that each "
            "checkpoint is validated."
        )
    loss, chosen = min(scored, key=lambda item: item[0])
    message = (
        f"FDP base selection: step {chosen.parent.name} has the lowest validation loss {loss:.6f} "
        f"({len(scored)} checkpoints: "
        + ", ".join(f"{p.parent.name}={value:.4f}" for value, p in scored)
        + ")"
        + (f"; not validated at their step, so not candidates: {', '.join(p.parent.name for _, p in unscored)}"
           if unscored else "")
    )
    logging.info(message)
    print(message, flush=True)
    return chosen
