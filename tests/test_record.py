"""lerobot-fdp-record writes a LeRobotDataset that loads with the declared features."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest
import torch

from lerobot_fdp.scripts.record import main


@pytest.mark.slow  # records whole episodes into a dataset
def test_record_metaworld_dataset_loads(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "reach"
    rc = main(["--env", "metaworld", "--task", "reach-v3", "--episodes", "2", "--cameras", "corner2",
               "--image-size", "32", "--output", str(out), "--repo-id", "local/reach", "--seed", "0"])
    assert rc == 0
    ds = LeRobotDataset("local/reach", root=out)
    assert ds.num_episodes == 2 and ds.fps == 80
    assert ds.features["observation.images.corner2"]["dtype"] == "image"
    item = ds[0]
    assert item["observation.state"].shape == (4,)
    assert item["observation.environment_state"].shape == (17,)
    assert item["action"].shape == (4,)
    assert item["observation.images.corner2"].shape == (3, 32, 32)
    assert item["task"].startswith("Metaworld reach")
    assert torch.isfinite(item["action"]).all()


@pytest.mark.slow  # records whole episodes into a dataset
def test_record_under_shift(tmp_path):
    out = tmp_path / "reach_color"
    assert main(["--env", "metaworld", "--task", "reach-v3", "--episodes", "1", "--cameras", "topview",
                 "--image-size", "32", "--output", str(out), "--shift", "color"]) == 0
    assert (out / "meta" / "info.json").exists()


@pytest.mark.parametrize(
    "flags, bad",
    [
        (["--task", "opendoor"], "opendoor"),
        (["--cameras", "top,eye"], "eye"),
        (["--shift", "blur"], "blur"),
        (["--env", "robosuite"], "robosuite"),
    ],
)
def test_bad_input_fails_clearly_and_writes_nothing(tmp_path, capsys, flags, bad):
    out = tmp_path / "ds"
    assert main(["--output", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert bad in err and "valid" in err
    assert not out.exists()


def test_existing_output_fails_and_is_untouched(tmp_path, capsys):
    out = tmp_path / "exists"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["--env", "metaworld", "--task", "reach-v3", "--output", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


@pytest.mark.slow  # records whole episodes into a dataset
def test_record_until_a_number_of_successes(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "door"
    # Door's seeds 13 and 14 fail (benchmarks/experiments/experts_success.py): 12..16 needs 5 rollouts for 3 demos.
    assert main(["--env", "adroit", "--task", "door", "--successes", "3", "--seed", "12", "--output", str(out)]) == 0
    assert LeRobotDataset("local/door", root=out).num_episodes == 3
    assert "(3/5)" in capsys.readouterr().out


@pytest.mark.slow  # records whole episodes into a dataset, twice
def test_the_same_seed_records_the_same_frames(tmp_path):
    """The runner re-records a lost dataset from its seed: the frames must be the same ones (the parquet
    files differ only in the ``datasets`` fingerprint of their header)."""
    import pyarrow.parquet as pq

    tables = []
    for name in ("first", "again"):
        out = tmp_path / name
        assert main(["--env", "metaworld", "--task", "push-v3", "--successes", "1", "--cameras", "corner2",
                     "--image-size", "32", "--placement", "narrow", "--output", str(out), "--seed", "7"]) == 0
        tables.append(pq.read_table(out / "data" / "chunk-000" / "file-000.parquet"))
    first, again = tables
    assert first.num_rows > 10 and first.column_names == again.column_names
    for column in first.column_names:
        assert first[column].to_pylist() == again[column].to_pylist(), column


def test_record_pusht_keeps_the_experts_successes_with_lerobots_keys(tmp_path, capsys):
    """``--env pusht``: LeRobot's env type, the scripted expert, the keys lerobot-eval feeds a policy."""
    pytest.importorskip("gym_pusht", reason="the project's 'pusht' extra")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "pusht"
    assert main(["--env", "pusht", "--successes", "2", "--seed", "1000", "--output", str(out)]) == 0
    assert "Expert success rate: 100.0% (2/2); wrote 2 episodes" in capsys.readouterr().out
    ds = LeRobotDataset("local/pusht", root=out)
    assert ds.num_episodes == 2 and ds.fps == 10
    item = ds[0]
    assert item["observation.image"].shape == (3, 96, 96) and item["observation.state"].shape == (2,)
    assert item["action"].shape == (2,)


@pytest.mark.parametrize("flags", [["--cameras", "top"], ["--shift", "color"], ["--image-size", "64"]])
def test_record_pusht_refuses_the_project_envs_flags(tmp_path, capsys, flags):
    out = tmp_path / "pusht"
    assert main(["--env", "pusht", "--output", str(out), *flags]) == 2
    assert f"{flags[0]} is not available with --env pusht" in capsys.readouterr().err
    assert not out.exists()
