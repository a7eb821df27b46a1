"""The files of a saved policy checkpoint, and the folders a checkpoint reference may name.

``PreTrainedPolicy.save_pretrained`` writes a *policy folder*: ``config.json`` (``CONFIG_NAME``) and
``model.safetensors`` (``WEIGHTS_NAME``), with LeRobot's processors beside them
(``PREPROCESSOR_CONFIG``); ``lerobot-train`` writes one per checkpoint,
``<run>/checkpoints/<step>/pretrained_model``, and links ``checkpoints/last`` to the newest step. The
names are huggingface_hub's and LeRobot's own constants, so they are the files LeRobot writes and reads.

The residual phase (``base_checkpoint``, ``--policy.base_path``) and the policy server's checks
(``lerobot_fdp.deploy.checks``, ``--pretrained_name_or_path``) both find a local checkpoint's files with
:func:`find_checkpoint_file`. The server's checks look in the policy folder only (``nested=False``):
LeRobot's server loads the folder it is given, so a run folder would fail there.
"""

from __future__ import annotations

from pathlib import Path

from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from lerobot.utils.constants import (
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
    PRETRAINED_MODEL_DIR,
)

__all__ = [
    "CONFIG_NAME",
    "PREPROCESSOR_CONFIG",
    "WEIGHTS_NAME",
    "checkpoint_folders",
    "find_checkpoint_file",
    "last_checkpoint_folder",
]

WEIGHTS_NAME = SAFETENSORS_SINGLE_FILE
PREPROCESSOR_CONFIG = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"


def last_checkpoint_folder(run: Path) -> Path:
    """The policy folder of a ``lerobot-train`` run folder's last checkpoint:
    ``run/checkpoints/last/pretrained_model`` (whether or not it exists)."""
    return Path(run) / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK / PRETRAINED_MODEL_DIR


def checkpoint_folders(path: Path, *, nested: bool = True) -> tuple[Path, ...]:
    """The folders a local checkpoint reference ``path`` may name, in the order they are looked in: the
    policy folder itself; with ``nested``, also its ``pretrained_model/`` (a step folder such as
    ``out/checkpoints/last``) and, as a ``lerobot-train`` run folder, its last checkpoint's
    (``last_checkpoint_folder``)."""
    path = Path(path).expanduser()
    if not nested:
        return (path,)
    return path, path / PRETRAINED_MODEL_DIR, last_checkpoint_folder(path)


def find_checkpoint_file(path_or_repo: str | Path, filename: str = CONFIG_NAME, *, nested: bool = True) -> Path | None:
    """``filename`` in the first of ``checkpoint_folders(path_or_repo, nested=nested)`` that holds it;
    None when none does, or when ``path_or_repo`` is not a local folder (e.g. a hub repo id: the
    caller downloads it)."""
    path = Path(path_or_repo).expanduser()
    if not path.is_dir():
        return None
    for folder in checkpoint_folders(path, nested=nested):
        if (folder / filename).is_file():
            return folder / filename
    return None
