"""Runs ``lerobot-train``'s ``main()`` in this process, once per argument list, and records what each run's
training loop was fed: per step, the batch's ``index`` and a digest of every tensor in it (as the
DataLoader yields it, before the preprocessor). With ``--hide-plugin`` the ``lerobot_policy_fdp`` and
``lerobot_fdp`` modules cannot be imported, so LeRobot's plugin discovery skips the plugin as if it were
not installed. (A helper of ``tests/test_plugin_hygiene.py``.)

    python tests/train_recorder.py OUT.json [--hide-plugin] -- ARGS... [--next-run ARGS...]

Writes ``{"runs": [{"batches": [...], "query": ..., "set_epoch": ..., "load_state_dict": ...}],
"plugin_imported": bool, "mujoco_imported": bool, "MUJOCO_GL": str | None}``.
"""

from __future__ import annotations

import hashlib
import importlib.abc
import json
import os
import sys
from pathlib import Path

HIDDEN = ("lerobot_policy_fdp", "lerobot_fdp")


class _HidePlugin(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {name!r} (hidden by tests/train_recorder.py)", name=name)


def digest(batch: dict) -> str:
    sha = hashlib.sha256()
    for key in sorted(batch):
        value = batch[key]
        if hasattr(value, "numpy"):
            sha.update(key.encode())
            sha.update(value.contiguous().numpy().tobytes())
    return sha.hexdigest()[:16]


def main() -> None:
    separator = sys.argv.index("--")
    out, *options = sys.argv[1:separator]
    hide = options == ["--hide-plugin"]
    runs_args, current = [], []
    for arg in sys.argv[separator + 1:]:
        if arg == "--next-run":
            runs_args.append(current)
            current = []
        else:
            current.append(arg)
    runs_args.append(current)
    if hide:
        sys.meta_path.insert(0, _HidePlugin())

    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.sampler import EpisodeAwareSampler
    from lerobot.scripts import lerobot_train
    from lerobot.utils.utils import cycle

    batches: list[dict] = []

    def recording_cycle(iterable):
        for batch in cycle(iterable):
            batches.append({"index": batch["index"].tolist(), "digest": digest(batch)})
            yield batch

    lerobot_train.cycle = recording_cycle
    runs = []
    for args in runs_args:
        batches = []
        sys.argv = ["lerobot-train", *args]
        lerobot_train.main()
        runs.append({
            "batches": batches,
            "query": DatasetReader._query_hf_dataset.__module__,
            "set_epoch": EpisodeAwareSampler.set_epoch.__module__,
            "load_state_dict": EpisodeAwareSampler.load_state_dict.__module__,
        })
    Path(out).write_text(json.dumps({
        "runs": runs,
        "plugin_imported": "lerobot_fdp" in sys.modules,
        "mujoco_imported": "mujoco" in sys.modules,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
    }))


if __name__ == "__main__":
    main()
