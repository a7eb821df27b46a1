"""``--env.placement``: the object/goal range scaled about its centre, alike in envs, configs and the recorder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig

from lerobot_fdp.envs.adroit import AdroitFDPEnv
from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv
from lerobot_fdp.envs.specs import PLACEMENTS
from lerobot_fdp.scripts.record import main as record_main


def _spread(env, key_slice, seeds=range(40)) -> np.ndarray:
    """Per-coordinate range (max - min) of ``environment_state[key_slice]`` over reset seeds."""
    values = np.stack([env.reset(seed=seed)[0]["environment_state"][key_slice] for seed in seeds])
    return values.max(axis=0) - values.min(axis=0), values.mean(axis=0)


@pytest.mark.parametrize("env_class, task, coords", [
    (MetaworldFDPEnv, "push-v3", slice(0, 2)),  # the puck's x, y
    (AdroitFDPEnv, "door", slice(5, 8)),  # the door handle's xyz
])
def test_placement_scales_the_range_about_its_centre(env_class, task, coords):
    spreads, centres = {}, {}
    for name in ("narrow", "default", "wide"):
        env = env_class(task, placement=name)
        spreads[name], centres[name] = _spread(env, coords)
        env.close()
    for name in ("narrow", "wide"):
        ratio = spreads[name] / spreads["default"]
        np.testing.assert_allclose(ratio, PLACEMENTS[name], rtol=0.15)  # 40 uniform draws per coordinate
        np.testing.assert_allclose(centres[name], centres["default"], atol=0.2 * spreads["default"].max())


def test_same_seed_same_scene_and_default_is_the_suites_range():
    plain, default, narrow = MetaworldFDPEnv("push-v3"), MetaworldFDPEnv("push-v3", placement="default"), MetaworldFDPEnv(
        "push-v3", placement=0.25)
    for seed in (3, 1000):
        a, b = plain.reset(seed=seed)[0], default.reset(seed=seed)[0]
        np.testing.assert_array_equal(a["environment_state"], b["environment_state"])
        c, d = narrow.reset(seed=seed)[0], narrow.reset(seed=seed)[0]
        np.testing.assert_array_equal(c["environment_state"], d["environment_state"])
    for env in (plain, default, narrow):
        env.close()


@pytest.mark.parametrize("placement", ["huge", "0", "-1", "nan"])
def test_bad_placement_names_the_value(placement):
    with pytest.raises(ValueError, match="placement") as err:
        EnvConfig.get_choice_class("fdp_metaworld")(task="push-v3", placement=placement)
    assert placement in str(err.value) and "narrow" in str(err.value)


def test_placement_on_a_task_without_a_range_fails_clearly():
    with pytest.raises(ValueError, match="pen.*door, relocate"):
        EnvConfig.get_choice_class("adroit")(task="pen", placement="narrow")


def test_config_passes_placement_to_the_env():
    cfg = EnvConfig.get_choice_class("fdp_metaworld")(task="push-v3", placement="wide")
    assert cfg.gym_kwargs["placement"] == "wide"


def test_bad_placement_in_the_recorder_writes_nothing(tmp_path, capsys):
    out = tmp_path / "ds"
    assert record_main(["--env", "adroit", "--task", "pen", "--placement", "narrow", "--output", str(out)]) == 2
    assert "--placement" in capsys.readouterr().err and not out.exists()
    assert record_main(["--env", "metaworld", "--task", "reach-v3", "--placement", "tiny", "--output", str(out)]) == 2
    assert "tiny" in capsys.readouterr().err and not out.exists()


def test_recorder_writes_the_placement_into_the_dataset_metadata(tmp_path):
    out = tmp_path / "ds"
    assert record_main(["--env", "metaworld", "--task", "reach-v3", "--episodes", "1", "--placement", "narrow",
                        "--seed", "7", "--output", str(out)]) == 0
    info = json.loads((out / "meta" / "recording.json").read_text())
    assert info["placement"] == "narrow" and info["placement_scale"] == PLACEMENTS["narrow"]
    assert (info["env"], info["task"], info["first_seed"], info["shift"]) == ("metaworld", "reach-v3", 7, "none")
