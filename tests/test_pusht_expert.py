"""The scripted PushT expert (``lerobot_fdp.experts.pusht``) meets LeRobot's success criterion on
``--env.type=pusht``'s env: coverage of the goal T above 95% within the env's 300 steps."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("gym_pusht", reason="the project's 'pusht' extra")

from lerobot_fdp.experts import make_expert  # noqa: E402


def rollout(expert, env, seed: int) -> tuple[bool, int, list[np.ndarray]]:
    env.reset(seed=seed)
    expert.reset(env.unwrapped, np.random.default_rng([seed, 12345]))
    actions = []
    for step in range(1, 301):
        actions.append(expert.act(env.unwrapped))
        _, _, terminated, truncated, info = env.step(actions[-1])
        if terminated or truncated:
            return bool(info["is_success"]), step, actions
    return False, 300, actions


def test_the_expert_solves_pusht_within_its_time_limit():
    env = gym.make("gym_pusht/PushT-v0", obs_type="state", max_episode_steps=300)
    expert = make_expert("pusht", "PushT-v0")
    outcomes = [rollout(expert, env, seed) for seed in range(1000, 1010)]  # the first test episodes
    assert [ok for ok, _, _ in outcomes] == [True] * 10
    assert max(steps for _, steps, _ in outcomes) < 300
    for _, _, actions in outcomes:  # targets stay inside the arena's walls (5 and 506)
        assert all(a.shape == (2,) and a.dtype == np.float32 and 5 < a.min() and a.max() < 506 for a in actions)
    again = rollout(expert, env, 1003)  # deterministic: the same episode again gives the same actions
    assert np.array_equal(np.stack(again[2]), np.stack(outcomes[3][2]))
