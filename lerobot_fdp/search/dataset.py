"""What the priority search reads of its dataset: the input keys the orders resolve against, and the
episodes that every run of the search holds out for its validation loss.

``lerobot-train --dataset.eval_split=f`` holds out, for every task, the last ``ceil(n * f)`` of its
``n`` episodes (``lerobot.datasets.factory.make_train_eval_datasets``, LeRobot 0.6.1). The rule
depends on the dataset and ``f`` alone, never on the policy, so every run of a search on one dataset
at one ``f`` is scored on the same held-out episodes; with the FDP policy's frame-keyed noise and
timesteps (``lerobot_fdp.policy.validation``) every run scores each held-out frame on the same draw,
so the validation losses of different candidates are comparable. ``held_out_episodes`` states the
rule, to record it in ``search.json`` and to check it before training; ``tests/test_search.py``
checks it against LeRobot's own split.
"""

from __future__ import annotations

import math

from lerobot.configs.types import FeatureType
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features


def input_keys(meta: LeRobotDatasetMetadata) -> list[str]:
    """The dataset's observation features as a policy sees them (what ``lerobot-train`` feeds FDP)."""
    features = dataset_to_policy_features(meta.features)
    return [key for key, feature in features.items() if feature.type is not FeatureType.ACTION]


def held_out_episodes(meta: LeRobotDatasetMetadata, eval_split: float) -> tuple[list[int], list[int]]:
    """(training episodes, held-out episodes) of ``lerobot-train --dataset.eval_split=eval_split``:
    per task (an episode's first task), the last ``ceil(n * eval_split)`` of its ``n`` episodes."""
    per_task: dict[str, list[int]] = {}
    for episode, tasks in enumerate(meta.episodes["tasks"]):
        per_task.setdefault(tasks[0] if tasks else "", []).append(episode)
    train, held_out = [], []
    for episodes in per_task.values():
        count = math.ceil(len(episodes) * eval_split)
        train += episodes[: len(episodes) - count]
        held_out += episodes[len(episodes) - count :]
    return sorted(train), sorted(held_out)
