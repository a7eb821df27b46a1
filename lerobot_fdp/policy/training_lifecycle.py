"""What a training run keeps beside the weights: the EMA, the step counter, the draw seed, their file.

``model.safetensors`` holds the EMA weights (what inference loads). ``fdp_training_state.safetensors``
next to it holds the rest of a run: the trained (raw) weights and the EMA shadow of the trainable
parameters, the EMA's step, the count of training steps and the seed of the training draws.
``lerobot-train --resume=true`` restores it, so a resumed run continues exactly. The training draws
(noise, timestep, CFG drop, image crop) are keyed by ``(draw seed, step, frame)`` (``draws``), so they
depend neither on how many processes share a batch nor on the draws LeRobot's data loader makes.

``TrainingLifecycle`` is the one owner of these: built with the trainable parameters' names and
tensors, it swaps the EMA weights in and out (``use_ema_weights``), advances the EMA after each
optimizer step (``after_optimizer_step``, which also holds the default process group so that a
multi-process run ends: ``process_group``), and saves and restores the training state.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import torch
from diffusers.training_utils import EMAModel
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from lerobot_fdp.policy.process_group import hold_default_process_group
from lerobot_fdp.policy.validation import ValidationLoss

TRAINING_STATE_FILE = "fdp_training_state.safetensors"
TRAINING_STATE_FORMAT = "1"


class TrainingLifecycle:
    """The EMA of the trainable parameters, the training step and the draw seed of one policy.

    ``model``: the module whose parameters with ``requires_grad`` the optimizer trains, named as in the
    checkpoint (``residual.blocks.0...``: ``FDPModel``); read at each use, so freezing after
    construction counts (and a deep copy of the policy keeps its own).
    """

    def __init__(self, model: nn.Module, use_ema: bool, ema_decay: float, ema_power: float):
        self.model = model
        self.use_ema, self.ema_decay, self.ema_power = use_ema, ema_decay, ema_power
        self.ema: EMAModel | None = None
        self.ema_active = False  # the EMA weights are in the parameters (the raw ones stored in the EMA)
        self.steps = 0  # training-mode forward calls: the step that keys the training draws
        # The seed of the training draws: the process's torch seed (lerobot-train's --seed, the same on
        # every process), read without consuming the global RNG.
        self.draw_seed = torch.initial_seed()
        self.validation = ValidationLoss()  # lerobot-train's held-out loss rounds

    def _trainable(self) -> list[tuple[str, nn.Parameter]]:
        return [(name, p) for name, p in self.model.named_parameters() if p.requires_grad]

    @property
    def parameters(self) -> list[nn.Parameter]:
        return [p for _, p in self._trainable()]

    @property
    def started(self) -> bool:
        """True once a training step or an EMA exists: a checkpoint then carries the training state."""
        return bool(self.steps) or self.ema is not None

    def _new_ema(self) -> EMAModel:
        return EMAModel(self.parameters, decay=self.ema_decay, use_ema_warmup=True, power=self.ema_power)

    def after_optimizer_step(self) -> None:
        """Advance the EMA (built at the first step) and keep the default process group alive."""
        hold_default_process_group()
        if not self.use_ema:
            return
        if self.ema is None:
            self.ema = self._new_ema()
        else:
            self.ema.step(self.parameters)

    def use_ema_weights(self, active: bool) -> None:
        """Swap the EMA weights into the parameters (``True``) or the trained ones back (``False``)."""
        if self.ema is None or active == self.ema_active:
            return
        parameters = self.parameters
        if active:
            self.ema.store(parameters)
            self.ema.copy_to(parameters)
        else:
            self.ema.restore(parameters)
        self.ema_active = active

    @contextmanager
    def ema_weights(self):
        """Within the block the EMA weights are in (what a checkpoint saves)."""
        was_active = self.ema_active
        self.use_ema_weights(True)
        try:
            yield
        finally:
            self.use_ema_weights(was_active)

    def save(self, path: Path) -> None:
        """Raw weights and EMA shadow of the trainable parameters only (a residual's frozen base is in
        ``model.safetensors``), with the EMA step, the training step and the draw seed."""
        metadata = {"format": TRAINING_STATE_FORMAT, "train_steps": str(self.steps), "draw_seed": str(self.draw_seed)}
        tensors = {}
        if self.ema is not None:
            named = self._trainable()
            raw = self.ema.temp_stored_params if self.ema_active else [p for _, p in named]
            for (name, _), weight, shadow in zip(named, raw, self.ema.shadow_params, strict=True):
                tensors[f"raw.{name}"] = weight.detach().cpu().contiguous()
                tensors[f"ema.{name}"] = shadow.detach().cpu().contiguous()
            metadata["ema_step"] = str(self.ema.optimization_step)
        save_file(tensors, str(path), metadata=metadata)

    def load(self, path: Path, eval_mode: bool) -> None:
        """Restore what ``save`` wrote: the EMA (shadow and step) and the raw weights, which go into the
        parameters; in ``eval_mode`` the EMA weights (those of ``model.safetensors``) are then swapped
        back in, the raw ones stored."""
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
        self.steps = int(metadata.get("train_steps", 0))
        self.draw_seed = int(metadata.get("draw_seed", self.draw_seed))
        named = self._trainable()
        names = [name for name, _ in named]
        saved = {key.split(".", 1)[1] for key in tensors if key.startswith("raw.")}
        if saved and saved != set(names):
            raise ValueError(
                f"{path} does not fit this policy's trainable parameters: missing {sorted(set(names) - saved)}, "
                f"unexpected {sorted(saved - set(names))}."
            )
        if not saved:
            return
        self.use_ema_weights(False)
        if self.use_ema and "ema_step" in metadata:
            self.ema = self._new_ema()
            self.ema.shadow_params = [
                tensors[f"ema.{name}"].to(device=p.device, dtype=p.dtype) for name, p in named
            ]
            self.ema.optimization_step = int(metadata["ema_step"])
        with torch.no_grad():
            for name, parameter in named:
                parameter.copy_(tensors[f"raw.{name}"])
        self.ema_active = False
        self.use_ema_weights(eval_mode)
