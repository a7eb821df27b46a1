"""lerobot_fdp.datasets.delta_query: the same items as LeRobot's own query, with 3 image decodes instead of 21."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset, io_utils

from lerobot_fdp.datasets import delta_query

FPS = 10
CAMERAS = ("observation.images.front", "observation.images.wrist")
# Two observation steps (the current one and the one before), an action chunk of 16 from one step back:
# E1's shape. Delta rows before an episode's start or after its end are padded (and flagged) by LeRobot.
DELTA_TIMESTAMPS = {**{cam: [-1 / FPS, 0.0] for cam in CAMERAS}, "observation.state": [-1 / FPS, 0.0],
                    "action": [i / FPS for i in range(-1, 15)]}


@pytest.fixture(scope="module")
def image_dataset(tmp_path_factory):
    """3 episodes of 12 frames: random 16x16 images from two cameras (stored in the parquet), state, action."""
    root = tmp_path_factory.mktemp("delta_query") / "images"
    image = {"dtype": "image", "shape": (16, 16, 3), "names": ["height", "width", "channels"]}
    features = {**{cam: image for cam in CAMERAS},
                "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
                "action": {"dtype": "float32", "shape": (2,), "names": None}}
    dataset = LeRobotDataset.create("local/delta_query", fps=FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(3):
        for _ in range(12):
            dataset.add_frame({**{cam: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) for cam in CAMERAS},
                               "observation.state": rng.standard_normal(3).astype(np.float32),
                               "action": rng.standard_normal(2).astype(np.float32), "task": "t"})
        dataset.save_episode()
    dataset.finalize()
    return root


@pytest.fixture
def count_decodes(monkeypatch):
    """How many images the dataset's transform turns into tensors."""
    calls = [0]
    original = io_utils.pil_to_chw_tensor

    def counting(img):
        calls[0] += 1
        return original(img)

    monkeypatch.setattr(io_utils, "pil_to_chw_tensor", counting)
    return calls


def items(root, episodes=None):
    dataset = LeRobotDataset("local/delta_query", root=root, delta_timestamps=DELTA_TIMESTAMPS, episodes=episodes)
    return [dataset[i] for i in range(len(dataset))]


@pytest.mark.parametrize("episodes", [None, [0, 2]])
def test_items_are_lerobots_bit_for_bit(image_dataset, episodes):
    """Every key of every item, the padding flags included, equals LeRobot 0.6.1's own, dtype and bits."""
    delta_query.uninstall()
    try:
        reference = items(image_dataset, episodes)
    finally:
        assert delta_query.install()
    fast = items(image_dataset, episodes)
    assert len(fast) == len(reference) == (36 if episodes is None else 24)
    for ref, new in zip(reference, fast, strict=True):
        assert ref.keys() == new.keys()
        for key, value in ref.items():
            if isinstance(value, torch.Tensor):
                assert new[key].dtype == value.dtype and torch.equal(new[key], value), key
            else:
                assert new[key] == value, key
    first = fast[0]
    assert first["action"].shape == (16, 2) and first[CAMERAS[0]].shape == (2, 3, 16, 16)
    # Frame 0 of a 12-frame episode asks for frames -1..14: the first and the last three are padding.
    assert first["action_is_pad"].tolist() == [True] + [False] * 12 + [True] * 3


def test_only_the_queried_frames_are_decoded(image_dataset, count_decodes):
    """Per item and camera: the current row (LeRobot's own read) plus the two observation steps. LeRobot's
    query decodes both cameras for each of the 2 + 2 + 16 delta rows as well."""
    delta_query.uninstall()
    try:
        dataset = LeRobotDataset("local/delta_query", root=image_dataset, delta_timestamps=DELTA_TIMESTAMPS)
        count_decodes[0] = 0
        dataset[5]
        assert count_decodes[0] == 2 * (1 + 2 + 2 + 2 + 16)
    finally:
        delta_query.install()
    dataset = LeRobotDataset("local/delta_query", root=image_dataset, delta_timestamps=DELTA_TIMESTAMPS)
    for index in (5, 6):
        count_decodes[0] = 0
        dataset[index]
        assert count_decodes[0] == 2 * (1 + 2)


def test_nothing_is_formatted_ahead_of_a_query(image_dataset, monkeypatch):
    """No whole-column cache: a sample formats its own delta rows only (the cache formatted every row of
    each numeric column on a reader's first query: 38-91 s and ~840 MB per process on 1M frames)."""
    assert delta_query.install()
    formatted = [0]
    original = io_utils.hf_transform_to_torch

    def counting(items_dict):
        formatted[0] += len(next(iter(items_dict.values())))
        return original(items_dict)

    dataset = LeRobotDataset("local/delta_query", root=image_dataset, delta_timestamps=DELTA_TIMESTAMPS)
    monkeypatch.setattr(dataset.reader.hf_dataset, "_format_kwargs", {"transform": counting})
    dataset[5]
    assert formatted[0] == 1 + 2 + 2 + 2 + 16  # the item's own row, then each delta key's rows


def test_constructing_an_fdp_config_installs_it_and_the_environment_switches_it_off(monkeypatch):
    from lerobot.datasets.dataset_reader import DatasetReader

    from lerobot_fdp.policy import FDPConfig

    delta_query.uninstall()
    FDPConfig(device="cpu")
    assert DatasetReader._query_hf_dataset is delta_query.query_hf_dataset
    monkeypatch.setenv(delta_query.ENV_SWITCH, "0")
    try:
        assert not delta_query.install()
        assert DatasetReader._query_hf_dataset is delta_query._lerobot_query_hf_dataset
        FDPConfig(device="cpu")
        assert DatasetReader._query_hf_dataset is delta_query._lerobot_query_hf_dataset
    finally:
        monkeypatch.delenv(delta_query.ENV_SWITCH)
        assert delta_query.install()


def test_another_lerobot_release_keeps_lerobots_method_and_says_so_once(monkeypatch, caplog):
    import lerobot
    from lerobot.datasets.dataset_reader import DatasetReader

    from lerobot_fdp import lerobot_version

    monkeypatch.setattr(lerobot, "__version__", "0.7.0")
    monkeypatch.setattr(lerobot_version, "_warned", set())
    try:
        assert not delta_query.install() and not delta_query.install()
        assert DatasetReader._query_hf_dataset is delta_query._lerobot_query_hf_dataset
        warnings = [r.getMessage() for r in caplog.records if r.name == lerobot_version.__name__]
        expected = ("lerobot_fdp.datasets.delta_query was written for LeRobot 0.6.1, this is LeRobot 0.7.0: "
                    "leaving LeRobot's own methods in place.")
        assert warnings == [expected]
    finally:
        monkeypatch.setattr(lerobot, "__version__", "0.6.1")
        assert delta_query.install()
