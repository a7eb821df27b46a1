"""Scripted experts succeed on seeded episodes."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from lerobot_fdp.envs.adroit import AdroitFDPEnv
from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv
from lerobot_fdp.experts import make_expert


def _success(env, expert, seed):
    env.reset(seed=seed)
    expert.reset(env, np.random.default_rng(seed))
    while True:
        _, _, terminated, truncated, info = env.step(expert.act(env))
        if terminated or truncated:
            return info["is_success"]


@pytest.mark.parametrize("task", ["reach-v3", "push-v3", "button-press-topdown-v3", "drawer-open-v3"])
def test_metaworld_expert_succeeds(task):
    env = MetaworldFDPEnv(task)
    expert = make_expert("metaworld", task)
    assert sum(_success(env, expert, seed) for seed in range(3)) >= 2
    env.close()


def test_adroit_door_expert_succeeds():
    """Unlatch, pull, go round the free edge and push: >= 90% over 50 seeds in the benchmark."""
    env = AdroitFDPEnv("door")
    expert = make_expert("adroit", "door")
    assert sum(_success(env, expert, seed) for seed in range(4)) >= 3
    env.close()


def test_unknown_expert_fails_clearly():
    with pytest.raises(ValueError, match="pen"):
        make_expert("adroit", "pen")
