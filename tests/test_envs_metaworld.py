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


@pytest.mark.parametrize("shift", ["none", "occlusion"])
def test_videos_from_a_policy_camera_are_the_observed_frames_rendered_once(shift):
    """``render_camera`` = a policy camera at the policy's size: ``render()`` is the frame the policy was
    given (under a shift too), the video renderer never makes a GL context, and the observations equal
    those of an env that renders its video separately."""
    make = lambda **kw: MetaworldFDPEnv(  # noqa: E731
        "push-v3", cameras=("corner2",), image_height=32, image_width=32, shift=shift, **kw
    )
    reused, separate = make(render_camera="corner2", render_size=32), make(render_size=24)
    obs, _ = reused.reset(seed=3)
    other, _ = separate.reset(seed=3)
    rng = np.random.default_rng(0)
    for t in range(12):
        if t:
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            obs, other = reused.step(action)[0], separate.step(action)[0]
        frame = reused.render()
        np.testing.assert_array_equal(frame, obs["pixels"]["corner2"])
        np.testing.assert_array_equal(obs["pixels"]["corner2"], other["pixels"]["corner2"])
        assert separate.render().shape == (24, 24, 3)
        frame[:] = 7  # the video gets a copy: the observation is untouched
        np.testing.assert_array_equal(obs["pixels"]["corner2"], other["pixels"]["corner2"])
        assert (obs["pixels"]["corner2"] != 7).any()
    assert reused._video_renderer._renderer is None and separate._video_renderer._renderer is not None
    reused.close()
    separate.close()


def test_envs_of_one_process_share_one_benchmark_and_reset_alike():
    """``metaworld.MT1`` (an env built and reset 50 times) is built once per task and process; envs built
    after it reset to the same states as the first."""
    from lerobot_fdp.envs.metaworld_env import task_benchmark

    first = MetaworldFDPEnv("push-v3")
    hits = task_benchmark.cache_info().hits
    second = MetaworldFDPEnv("push-v3", placement="narrow")
    third = MetaworldFDPEnv("push-v3")
    assert task_benchmark.cache_info().hits == hits + 2
    for seed in (0, 7):
        np.testing.assert_array_equal(first.reset(seed=seed)[0]["environment_state"],
                                      third.reset(seed=seed)[0]["environment_state"])
    assert not np.array_equal(first.reset(seed=7)[0]["environment_state"],
                              second.reset(seed=7)[0]["environment_state"])  # its own placement range
    for env in (first, second, third):
        env.close()


def test_bad_render_camera_fails_naming_the_flag():
    config = EnvConfig.get_choice_class("fdp_metaworld")
    with pytest.raises(ValueError, match="render_camera 'corner4'.*corner2"):
        config(task="push-v3", render_camera="corner4")
    with pytest.raises(ValueError, match="render_size must be positive"):
        config(task="push-v3", render_size=0)
    assert config(task="push-v3", cameras="corner2", render_camera="corner2").gym_kwargs["render_camera"] == "corner2"
    assert config(task="push-v3").gym_kwargs["render_camera"] is None
