"""Delta-timestamp queries that decode only the column they ask for (LeRobot 0.6.1).

A policy with an action chunk and an observation history (``delta_timestamps``) makes
``LeRobotDataset.__getitem__`` fetch, for each delta key, the rows around the sample:
``DatasetReader._query_hf_dataset`` reads them as ``hf_dataset[key][indices]``, and a ``datasets``
``Column`` formats whole rows, so the dataset's transform (``hf_transform_to_torch``) decodes every
image column of every one of those rows and throws them away. On the E1 vision data (images stored in
the parquet files, 2 observation steps, 16 actions) that is 21 PNG decodes per sample instead of 3, and
about 85% of a training step (huggingface/lerobot#4392 reports the same).

:func:`install` replaces that one method. Each delta key is read from a one-column view of the same
``hf_dataset`` through the same transform, so every item is the one LeRobot builds, bit for bit
(``tests/test_delta_query.py``); numeric keys are formatted once per reader and then indexed, image keys
decode only the frames asked for. Installed when ``lerobot_fdp`` is imported (LeRobot's CLIs import it
with the plugin); set ``LEROBOT_FDP_LEROBOT_DELTA_QUERY=0`` to keep LeRobot's own method.
"""

from __future__ import annotations

import os

import torch
from lerobot.datasets.dataset_reader import DatasetReader

ENV_SWITCH = "LEROBOT_FDP_LEROBOT_DELTA_QUERY"
_lerobot_query_hf_dataset = DatasetReader._query_hf_dataset


class _DeltaColumns:
    """Per-key readers for one ``hf_dataset``: a stacked tensor for numeric keys, a 1-column view otherwise."""

    def __init__(self, hf_dataset, image_keys: set[str]):
        self.hf_dataset = hf_dataset
        self.image_keys = image_keys
        self._columns: dict[str, object] = {}

    def get(self, key: str, relative_indices: list[int]) -> torch.Tensor:
        column = self._columns.get(key)
        if column is None:
            column = view = self.hf_dataset.select_columns([key])  # keeps the dataset's transform
            if key not in self.image_keys:
                try:
                    column = torch.stack(view[:][key])  # (N, *shape)
                except (TypeError, RuntimeError):  # not one tensor shape: index the view
                    pass
            self._columns[key] = column
        if isinstance(column, torch.Tensor):
            return column[relative_indices]  # (T, *shape)
        return torch.stack(column[relative_indices][key])  # (T, C, H, W), only these T frames decoded


def query_hf_dataset(self: DatasetReader, query_indices: dict[str, list[int]]) -> dict:
    """``DatasetReader._query_hf_dataset`` reading only the queried column of the queried rows."""
    columns = self.__dict__.get("_fdp_delta_columns")
    if columns is None or columns.hf_dataset is not self.hf_dataset:
        columns = _DeltaColumns(self.hf_dataset, set(self._meta.image_keys))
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
    """Replace ``DatasetReader._query_hf_dataset`` (idempotent); False when switched off by the environment."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        uninstall()
        return False
    DatasetReader._query_hf_dataset = query_hf_dataset
    return True


def uninstall() -> None:
    """Restore LeRobot's own method."""
    DatasetReader._query_hf_dataset = _lerobot_query_hf_dataset
