"""fdp_metaworld env type: all 50 v3 tasks, three modalities, success."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

import lerobot_fdp  # noqa: F401
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.envs.utils import preprocess_observation

from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv
from lerobot_fdp.envs.specs import METAWORLD_DIMS, METAWORLD_TASKS
from lerobot_fdp.experts.metaworld_experts import policy_class_name


def test_task_list_is_metaworlds_and_every_task_has_an_expert():
    import metaworld.policies as policies
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert tuple(ALL_V3_ENVIRONMENTS) == METAWORLD_TASKS and len(METAWORLD_TASKS) == 50
    for task in METAWORLD_TASKS:
        assert hasattr(policies, policy_class_name(task)), task


def test_modalities_and_success():
    env = MetaworldFDPEnv("reach-v3", cameras=("corner2",), image_height=64, image_width=64)
    obs, _ = env.reset(seed=0)
    n_robot, n_env, n_act = METAWORLD_DIMS
    assert obs["agent_pos"].shape == (n_robot,) and obs["environment_state"].shape == (n_env,)
    assert env.action_space.shape == (n_act,)
    np.testing.assert_allclose(obs["agent_pos"], env.raw_obs[:4])
    np.testing.assert_allclose(obs["environment_state"][-3:], env.raw_obs[36:39])
    assert obs["pixels"]["corner2"].shape == (64, 64, 3)
    goal = env.raw_obs[36:39]
    for _ in range(200):  # a proportional controller reaches the goal
        action = np.append(np.clip(10 * (goal - env.raw_obs[:3]), -1, 1), 0.0).astype(np.float32)
        _, _, terminated, _, info = env.step(action)
        if terminated:
            break
    assert info["is_success"] and terminated
    env.close()


def test_seeds_randomise_goal():
    env = MetaworldFDPEnv("push-v3")
    a = env.reset(seed=0)[0]["environment_state"]
    b = env.reset(seed=1)[0]["environment_state"]
    c = env.reset(seed=0)[0]["environment_state"]
    assert not np.allclose(a, b) and np.allclose(a, c)
    env.close()


def test_lerobot_make_env():
    cfg = EnvConfig.get_choice_class("fdp_metaworld")(task="push-v3", cameras="topview", image_size=32)
    vec = make_env(cfg, n_envs=1)["fdp_metaworld"][0]
    batch = preprocess_observation(vec.reset(seed=[1000])[0])
    assert batch["observation.environment_state"].shape == (1, METAWORLD_DIMS[1])
    assert batch["observation.images.topview"].shape == (1, 3, 32, 32)
    vec.close()


def test_unknown_task_fails_clearly():
    with pytest.raises(ValueError, match="push-v2"):
        EnvConfig.get_choice_class("fdp_metaworld")(task="push-v2")
