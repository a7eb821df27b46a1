"""Delta-timestamp queries that decode only the column they ask for (LeRobot 0.6.1).

A policy with an action chunk and an observation history (``delta_timestamps``) makes
``LeRobotDataset.__getitem__`` fetch, for each delta key, the rows around the sample:
``DatasetReader._query_hf_dataset`` reads them as ``hf_dataset[key][indices]``, and a ``datasets``
``Column`` formats whole rows, so the dataset's transform (``hf_transform_to_torch``) decodes every
image column of every one of those rows and throws them away. On the E1 vision data (images stored in
the parquet files, 2 observation steps, 16 actions) that is 21 PNG decodes per sample instead of 3
(huggingface/lerobot#4392 reports the same; what it costs a training step: docs/training.md).

:func:`install` replaces that one method. Each delta key is read from a one-column view of the same
``hf_dataset`` through the same transform, so every item is the one LeRobot builds, bit for bit
(``tests/test_delta_query.py``), and image keys decode only the frames asked for. Nothing is formatted
ahead of a query: no whole-column cache, whose start-up cost in every process and DataLoader worker
outweighed what it saved (measured in docs/lerobot-fixes.md, "No column cache"). Installed for runs
that train an FDP policy (when an ``FDPConfig`` is constructed, which ``lerobot-train`` does before it
builds the dataset), never by ``import lerobot_fdp``
alone, and only where LeRobot's method is the one it was read from (0.6.1, and main at 0.6.2:
:mod:`lerobot_fdp.lerobot_version`); set
``LEROBOT_FDP_LEROBOT_DELTA_QUERY=0`` to keep LeRobot's own method. ``docs/lerobot-fixes.md``.
"""

from __future__ import annotations

import os

import torch
from lerobot.datasets.dataset_reader import DatasetReader

from lerobot_fdp.lerobot_version import fixes_apply

ENV_SWITCH = "LEROBOT_FDP_LEROBOT_DELTA_QUERY"
_lerobot_query_hf_dataset = DatasetReader._query_hf_dataset


class _DeltaColumns:
    """One-column views of one ``hf_dataset``, each keeping the dataset's transform."""

    def __init__(self, hf_dataset):
        self.hf_dataset = hf_dataset
        self._views: dict[str, object] = {}

    def get(self, key: str, relative_indices: list[int]) -> torch.Tensor:
        """The rows ``relative_indices`` of column ``key``, stacked: ``(T, *shape)``; only these T rows of
        this one column are formatted (and, for an image key, decoded)."""
        view = self._views.get(key)
        if view is None:
            view = self._views[key] = self.hf_dataset.select_columns([key])
        return torch.stack(view[relative_indices][key])


def query_hf_dataset(self: DatasetReader, query_indices: dict[str, list[int]]) -> dict:
    """``DatasetReader._query_hf_dataset`` reading only the queried column of the queried rows."""
    columns = self.__dict__.get("_fdp_delta_columns")
    if columns is None or columns.hf_dataset is not self.hf_dataset:
        columns = _DeltaColumns(self.hf_dataset)
        self.__dict__["_fdp_delta_columns"] = columns
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        relative_indices = (
            q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        )
        result[key] = columns.get(key, relative_indices)
    return result


def install() -> bool:
    """Replace ``DatasetReader._query_hf_dataset`` (idempotent). False, with LeRobot's method kept, when
    switched off by the environment, on a LeRobot release it was not checked on, or where LeRobot's method is
    not the code it was read from (``lerobot_version.fixes_apply``)."""
    if os.environ.get(ENV_SWITCH, "1") == "0" or not fixes_apply(__name__, _lerobot_query_hf_dataset):
        uninstall()
        return False
    DatasetReader._query_hf_dataset = query_hf_dataset
    return True


def uninstall() -> None:
    """Restore LeRobot's own method."""
    DatasetReader._query_hf_dataset = _lerobot_query_hf_dataset
