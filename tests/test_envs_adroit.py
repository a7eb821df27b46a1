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
from lerobot_fdp.envs.specs import ADROIT_CAMERA_NAMES, ADROIT_DIMS, ADROIT_MAX_EPISODE_STEPS

DOOR_ROBOT, DOOR_ENV, DOOR_ACTION = ADROIT_DIMS["door"]
DOOR_CAMERA = ADROIT_CAMERA_NAMES[0]  # any valid camera


def test_specs_are_the_papers():
    """The one independent check of the Adroit facts: the paper's appendix table
    ("Environment specifications": Rob. / Env. Obs. Dim., Action Dim., Max. Len.)."""
    paper = {"door": (27, 12, 28), "hammer": (33, 13, 26), "pen": (24, 21, 24), "relocate": (30, 9, 30)}
    assert ADROIT_DIMS == paper
    assert ADROIT_MAX_EPISODE_STEPS == 475


@pytest.mark.parametrize("task", list(ADROIT_DIMS))
def test_state_split_matches_specs_and_full_observation(task):
    n_robot, n_env, n_act = ADROIT_DIMS[task]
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
    _, _, terminated, _, info = env.step(np.zeros(DOOR_ACTION, np.float32))
    assert info["is_success"] and terminated
    env.close()


def test_episode_length_is_paper_max_length():
    env = AdroitFDPEnv("door", max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(4):
        assert not env.step(np.zeros(DOOR_ACTION, np.float32))[3]
    assert env.step(np.zeros(DOOR_ACTION, np.float32))[3]
    assert AdroitFDPEnv("door")._max_episode_steps == ADROIT_MAX_EPISODE_STEPS
    assert EnvConfig.get_choice_class("adroit")().gym_kwargs["max_episode_steps"] == ADROIT_MAX_EPISODE_STEPS


def test_cameras_render_small_uint8_frames():
    env = AdroitFDPEnv("door", cameras=ADROIT_CAMERA_NAMES, image_height=64, image_width=80, render_size=40)
    obs, _ = env.reset(seed=0)
    images = [obs["pixels"][cam] for cam in ADROIT_CAMERA_NAMES]
    for img in images:
        assert img.shape == (64, 80, 3) and img.dtype == np.uint8 and img.std() > 5
    assert all(not np.array_equal(a, b) for i, a in enumerate(images) for b in images[i + 1 :])
    assert env.render().shape == (40, 40, 3)
    env.close()


def test_lerobot_make_env_rollout_keys():
    cam = DOOR_CAMERA
    cfg = EnvConfig.get_choice_class("adroit")(task="door", cameras=cam, image_size=48, episode_length=3)
    assert cfg.features_map[f"pixels/{cam}"] == f"observation.images.{cam}"
    vec = make_env(cfg, n_envs=2)["adroit"][0]
    obs, _ = vec.reset(seed=[1000, 1001])
    batch = preprocess_observation(obs)
    assert batch["observation.state"].shape == (2, DOOR_ROBOT)
    assert batch["observation.environment_state"].shape == (2, DOOR_ENV)
    assert batch[f"observation.images.{cam}"].shape == (2, 3, 48, 48)
    assert vec.call("_max_episode_steps")[0] == 3
    for _ in range(3):
        _, _, _, truncated, info = vec.step(np.zeros((2, DOOR_ACTION), np.float32))
    assert truncated.all() and "is_success" in info
    vec.close()


@pytest.mark.parametrize(
    "kwargs, bad",
    [({"task": "drawer"}, "drawer"), ({"cameras": f"{DOOR_CAMERA},nope"}, "nope"), ({"shift": "blur"}, "blur")],
)
def test_bad_config_names_the_bad_value(kwargs, bad):
    with pytest.raises(ValueError, match=bad):
        EnvConfig.get_choice_class("adroit")(**kwargs)
