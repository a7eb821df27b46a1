"""What ``FDPPolicy`` relies on in LeRobot's saving and training engine, which changed after 0.6.1.

Saving. LeRobot 0.6.1's ``PreTrainedPolicy._save_pretrained(save_directory, state_dict=None)`` takes a
gathered state dict under FSDP and is called on the main process only. LeRobot's main branch (0.6.2) has
``_save_pretrained(save_directory)``: it gathers a sharded policy's state itself
(``lerobot.distributed.checkpoint``), is called on every process and writes on the main one only. Which one
this LeRobot has is read once from the parent's signature (:func:`save_lerobot_weights`); whether the local
parameters are the whole policy (:func:`whole_state`) and whether this process writes (:func:`writes_files`)
work on both.

Training flags. LeRobot's main branch adds ``--ema.enable`` (its own EMA, saved to ``pretrained_model_ema/``),
sharded training (``--parallelism.dp_shard``: FSDP2, HSDP) and gradient accumulation
(``--accelerator.gradient_accumulation.steps``); :func:`check_train_flags` refuses each for an FDP run
before its first step, naming the flag (DDP, ``--parallelism.dp_replicate`` or plain ``torchrun``, trains
FDP as on 0.6.1). LeRobot 0.6.1's parser rejects these flags itself.
"""

from __future__ import annotations

import functools
import inspect
from pathlib import Path

import torch
from lerobot.configs import parser
from lerobot.policies.pretrained import PreTrainedPolicy


@functools.cache
def takes_state_dict(save_function) -> bool:
    """Whether LeRobot's ``_save_pretrained`` (the function) takes 0.6.1's ``state_dict``; read once."""
    return "state_dict" in inspect.signature(save_function).parameters


SAVE_TAKES_STATE_DICT = takes_state_dict(PreTrainedPolicy._save_pretrained)
"""True for LeRobot 0.6.1's ``_save_pretrained(save_directory, state_dict=None)``, False for main's
``_save_pretrained(save_directory)``."""


def save_lerobot_weights(save, save_directory: Path, state_dict: dict | None) -> None:
    """``save``: ``super()._save_pretrained`` (config.json and model.safetensors), called as this LeRobot
    takes it. ``state_dict`` (0.6.1's FSDP) cannot be passed to a LeRobot that gathers it itself."""
    if takes_state_dict(getattr(save, "__func__", save)):
        save(save_directory, state_dict=state_dict)
    elif state_dict is None:
        save(save_directory)
    else:
        raise TypeError("this LeRobot's PreTrainedPolicy._save_pretrained gathers the state dict itself: "
                        "call save_pretrained(save_directory) without state_dict")


def whole_state(policy: torch.nn.Module, state_dict: dict | None) -> bool:
    """Whether ``policy``'s local parameters are the whole policy: not under FSDP (on 0.6.1, a gathered
    ``state_dict`` given; after, ``lerobot.distributed.checkpoint.is_sharded_module``, where it exists)."""
    if state_dict is not None:
        return False
    try:
        from lerobot.distributed.checkpoint import is_sharded_module
    except ImportError:  # LeRobot 0.6.1
        return True
    return not is_sharded_module(policy)


def writes_files() -> bool:
    """Whether this process writes a checkpoint's files: the main one (rank 0) or the only one. LeRobot's
    main calls ``save_pretrained`` on every process of a multi-process run (0.6.1: on the main one only)."""
    return not (torch.distributed.is_available() and torch.distributed.is_initialized()) or (
        torch.distributed.get_rank() == 0
    )


def _train_option(name: str) -> tuple[str | None, str]:
    """``lerobot-train``'s option ``name`` (dotted, as on the command line) and where it was set: from the
    command line, else from the ``--config_path`` file (JSON or YAML, as draccus reads it); (None, "")
    when neither sets it."""
    value = parser.parse_arg(name)
    if value is not None:
        return value, f"--{name}={value}"
    config_path = parser.parse_arg("config_path")
    if not config_path or not Path(config_path).is_file():
        return None, ""
    import yaml  # draccus's dependency; reads JSON too

    try:
        node = yaml.safe_load(Path(config_path).read_text())
    except (OSError, yaml.YAMLError):
        return None, ""  # lerobot-train names what is wrong with the file
    for part in name.split("."):
        if not isinstance(node, dict) or part not in node:
            return None, ""
        node = node[part]
    return str(node), f"{name}: {node} (in --config_path={config_path})"


def _true(value: str) -> bool:
    return value.strip().lower() in {"true", "1", "yes", "on", "t", "y"}


# lerobot-train's options FDP refuses: (option, whether a value of it is refused, why and what to do instead).
REFUSED_TRAIN_OPTIONS = (
    (
        "ema.enable",
        _true,
        "FDP keeps its own EMA of the weights (--policy.use_ema, on by default; --policy.ema_decay, "
        "--policy.ema_power): each checkpoint's model.safetensors holds its EMA weights, its validation loss "
        "scores them, and fdp_training_state.safetensors resumes it. LeRobot's EMA would average FDP's "
        "trained weights a second time, into pretrained_model_ema/. Drop --ema.enable.",
    ),
    (
        "parallelism.dp_shard",
        lambda value: value.strip() != "1",
        "FDP does not train sharded (FSDP2, HSDP): its EMA, its training state and its frozen base "
        "hold every parameter whole on every process. Train with several processes under DDP: "
        "torchrun --nproc_per_node=N lerobot-train ... without --parallelism.dp_shard (LeRobot's default).",
    ),
    (
        "accelerator.gradient_accumulation.steps",
        lambda value: value.strip() != "1",
        "FDP counts a training step per forward pass (it keys the training draws, the steps of "
        "validation.json and the resumed state), so gradient accumulation is not supported. Use a larger "
        "--batch_size, or more processes (torchrun --nproc_per_node=N).",
    ),
)


def check_train_flags() -> None:
    """Raise ValueError naming the ``lerobot-train`` option FDP does not train under (``REFUSED_TRAIN_OPTIONS``,
    the module's docstring); called by ``FDPPolicy.__init__`` in a training run, before the first step."""
    for name, refused, why in REFUSED_TRAIN_OPTIONS:
        value, given = _train_option(name)
        if value is not None and refused(value):
            raise ValueError(f"{given}: {why}")
