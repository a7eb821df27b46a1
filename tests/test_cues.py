"""``--env.cue`` (E5): a square whose colour shows the previous action, drawn on the frames only."""

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

from lerobot_fdp.envs.cues import CUES, ActionCue
from lerobot_fdp.scripts.record import main as record

BLANK = np.full((20, 30, 3), 7, np.uint8)


def shown(condition: str, actions, seed: int = 0, size: float = 0.25) -> list[np.ndarray]:
    """The cue's colour on the frame after each of ``actions`` (the first: after reset)."""
    cue = ActionCue(condition, size)
    cue.reset(seed)
    colours = [cue.draw(BLANK)[0, 0].copy()]
    for action in actions:
        cue.executed(action)
        colours.append(cue.draw(BLANK)[0, 0].copy())
    return colours


def test_each_condition_shows_what_it_says():
    actions = [np.array([1.0, -1.0, 0.0, 0.5]), np.array([0.2, 0.4, -0.6, 0.0])]
    as_trained = shown("as_trained", actions)
    assert [c.tolist() for c in as_trained] == [[128, 128, 128], [255, 0, 128], [153, 178, 51]]
    assert [c.tolist() for c in shown("flipped", actions)] == [[128, 128, 128], [0, 255, 128], [102, 76, 204]]
    assert all(c.tolist() == [128, 128, 128] for c in shown("neutral", actions))
    random = shown("random", actions * 5, seed=3)
    assert len({tuple(c) for c in random}) == len(random)  # a new colour at every step
    assert all(np.array_equal(a, b) for a, b in zip(random, shown("random", actions * 5, seed=3), strict=True))
    assert not np.array_equal(random[1], shown("random", actions, seed=4)[1])


def test_the_cue_covers_its_square_only_and_none_draws_nothing():
    cue = ActionCue("as_trained", 0.25)
    cue.reset(0)
    cue.executed([1.0, 1.0, 1.0])
    drawn = cue.draw(BLANK)
    side = round(0.25 * 20)
    assert (drawn[:side, :side] == 255).all()
    assert np.array_equal(drawn[side:], BLANK[side:]) and np.array_equal(drawn[:, side:], BLANK[:, side:])
    assert (BLANK == 7).all()  # a copy is drawn on
    assert ActionCue("none").draw(BLANK) is BLANK
    one_dim = ActionCue("as_trained")
    one_dim.executed([-1.0])  # fewer than three action dimensions: the others shown as zero
    assert one_dim.draw(BLANK)[0, 0].tolist() == [0, 128, 128]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"cue": "mirror"}, r"Unknown --env.cue 'mirror'; valid: none, as_trained, neutral, flipped, random"),
    ({"cue": "as_trained", "cue_size": 1.5}, r"--env.cue_size must be in \(0, 1\]"),
])
def test_a_bad_cue_fails_at_config_parse_naming_the_accepted_values(kwargs, message):
    from lerobot_fdp.envs.configs import AdroitEnvConfig, FDPMetaworldEnvConfig

    for config in (AdroitEnvConfig, FDPMetaworldEnvConfig):
        with pytest.raises(ValueError, match=message):
            config(cameras="top" if config is AdroitEnvConfig else "corner2", **kwargs)


def test_the_env_config_passes_the_cue_to_the_env():
    from lerobot_fdp.envs.configs import FDPMetaworldEnvConfig

    config = FDPMetaworldEnvConfig(task="reach-v3", cameras="corner2", cue="flipped", cue_size=0.5)
    assert config.gym_kwargs["cue"] == "flipped" and config.gym_kwargs["cue_size"] == 0.5
    assert set(CUES) == {"none", "as_trained", "neutral", "flipped", "random"}


@pytest.mark.slow  # MuJoCo rendering, one short episode per condition
def test_the_cue_changes_the_frames_only_never_the_simulation():
    from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv

    actions = np.random.default_rng(0).uniform(-1, 1, (6, 4)).astype(np.float32)
    runs = {}
    for condition in ("none", "as_trained", "flipped"):
        env = MetaworldFDPEnv(task="reach-v3", cameras=("corner2",), image_height=32, image_width=32, cue=condition)
        observations = [env.reset(seed=5)[0]] + [env.step(a)[0] for a in actions]
        env.close()
        runs[condition] = observations
    for condition in ("as_trained", "flipped"):
        for plain, cued, previous in zip(runs["none"], runs[condition], [None, *actions], strict=True):
            assert np.array_equal(plain["agent_pos"], cued["agent_pos"])
            assert np.array_equal(plain["environment_state"], cued["environment_state"])
            frame, reference = cued["pixels"]["corner2"], plain["pixels"]["corner2"]
            assert np.array_equal(frame[8:], reference[8:]) and np.array_equal(frame[:, 8:], reference[:, 8:])
            value = np.zeros(3) if previous is None else previous[:3] * (-1 if condition == "flipped" else 1)
            assert frame[0, 0].tolist() == np.round((value + 1) * 127.5).astype(np.uint8).tolist()


@pytest.mark.slow  # records one episode into a dataset
def test_a_recorded_demonstration_shows_the_experts_previous_action_and_records_the_cue(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "reach"
    assert record(["--env", "metaworld", "--task", "reach-v3", "--episodes", "1", "--cameras", "corner2",
                   "--image-size", "32", "--output", str(out), "--repo-id", "local/reach", "--cue", "as_trained"]) == 0
    info = json.loads((out / "meta" / "recording.json").read_text())
    assert info["cue"] == "as_trained" and info["cue_size"] == 0.25
    dataset = LeRobotDataset("local/reach", root=out)
    corner = torch.stack([dataset[i]["observation.images.corner2"][:, 0, 0] for i in range(1, 6)])  # (5, 3)
    previous = torch.stack([dataset[i]["action"][:3] for i in range(0, 5)])  # the action before each frame
    expected = torch.round((previous.clamp(-1, 1) + 1) * 127.5) / 255
    torch.testing.assert_close(corner, expected, rtol=0, atol=1e-6)


def test_a_cue_without_cameras_is_refused_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "ds"
    assert record(["--env", "metaworld", "--task", "reach-v3", "--output", str(out), "--cue", "as_trained"]) == 2
    assert "--cue=as_trained draws in the cameras; give --cameras" in capsys.readouterr().err
    assert not out.exists()
