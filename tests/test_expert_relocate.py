"""The scripted Adroit Relocate expert moves the ball to the target on seeded episodes."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from lerobot_fdp.envs.adroit import AdroitFDPEnv
from lerobot_fdp.experts import make_expert


def test_adroit_relocate_expert_succeeds():
    env = AdroitFDPEnv("relocate")  # the paper's episode length, ends on success (as the recorder)
    expert = make_expert("adroit", "relocate")
    successes = []
    for seed in range(4):
        env.reset(seed=seed)
        expert.reset(env, np.random.default_rng([seed, 12345]))  # the recorder's seeding
        while True:
            _, _, terminated, truncated, info = env.step(expert.act(env))
            if terminated or truncated:
                break
        successes.append(info["is_success"])
    env.close()
    assert sum(successes) >= 3, successes
