"""Adroit env type: paper's state/env-state split, cameras, success, lerobot make_env."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

import lerobot_fdp  # noqa: F401  (registers env types)
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.envs.utils import preprocess_observation

from lerobot_fdp.envs.adroit import AdroitFDPEnv

PAPER_DIMS = {"door": (27, 12, 28), "hammer": (33, 13, 26), "pen": (24, 21, 24), "relocate": (30, 9, 30)}


@pytest.mark.parametrize("task", list(PAPER_DIMS))
def test_state_split_matches_paper_and_full_observation(task):
    n_robot, n_env, n_act = PAPER_DIMS[task]
    env = AdroitFDPEnv(task)
    obs, info = env.reset(seed=3)
    assert obs["agent_pos"].shape == (n_robot,) and obs["environment_state"].shape == (n_env,)
    assert env.action_space.shape == (n_act,)
    full = env.inner._get_obs()
    np.testing.assert_allclose(np.concatenate([obs["agent_pos"], obs["environment_state"]]), full)
    assert info["is_success"] is False
    obs, _, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(info["is_success"], bool) and not truncated
    env.close()


def test_door_reports_success_and_terminates():
    env = AdroitFDPEnv("door")
    env.reset(seed=0)
    env.data.qpos[env.inner.door_hinge_addrs] = 1.5  # open the door by hand
    _, _, terminated, _, info = env.step(np.zeros(28, np.float32))
    assert info["is_success"] and terminated
    env.close()


def test_episode_length_is_paper_max_length():
    env = AdroitFDPEnv("door", max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(4):
        assert not env.step(np.zeros(28, np.float32))[3]
    assert env.step(np.zeros(28, np.float32))[3]
    assert AdroitFDPEnv("door")._max_episode_steps == 475
    assert EnvConfig.get_choice_class("adroit")().gym_kwargs["max_episode_steps"] == 475


def test_cameras_render_small_uint8_frames():
    env = AdroitFDPEnv("door", cameras=("top", "front"), image_height=64, image_width=80)
    obs, _ = env.reset(seed=0)
    for cam in ("top", "front"):
        img = obs["pixels"][cam]
        assert img.shape == (64, 80, 3) and img.dtype == np.uint8 and img.std() > 5
    assert not np.array_equal(obs["pixels"]["top"], obs["pixels"]["front"])
    assert env.render().shape == (128, 128, 3)
    env.close()


def test_lerobot_make_env_rollout_keys():
    cfg = EnvConfig.get_choice_class("adroit")(task="door", cameras="top", image_size=48, episode_length=3)
    assert cfg.features_map["pixels/top"] == "observation.images.top"
    vec = make_env(cfg, n_envs=2)["adroit"][0]
    obs, _ = vec.reset(seed=[1000, 1001])
    batch = preprocess_observation(obs)
    assert batch["observation.state"].shape == (2, 27)
    assert batch["observation.environment_state"].shape == (2, 12)
    assert batch["observation.images.top"].shape == (2, 3, 48, 48)
    assert vec.call("_max_episode_steps")[0] == 3
    for _ in range(3):
        _, _, _, truncated, info = vec.step(np.zeros((2, 28), np.float32))
    assert truncated.all() and "is_success" in info
    vec.close()


@pytest.mark.parametrize(
    "kwargs, bad", [({"task": "drawer"}, "drawer"), ({"cameras": "top,nope"}, "nope"), ({"shift": "blur"}, "blur")]
)
def test_bad_config_names_the_bad_value(kwargs, bad):
    with pytest.raises(ValueError, match=bad):
        EnvConfig.get_choice_class("adroit")(**kwargs)
