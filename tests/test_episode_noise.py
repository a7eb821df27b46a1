"""Each chunk's initial noise is keyed by its episode and its index in it, never drawn from the global
RNG (issue 62, item 1): the same episode gets the same noise at any batch size and batch position, and
``lerobot-eval`` keys episodes by their env seeds (``rollout_seeds``). The end-to-end check, per-episode
rewards at ``--eval.batch_size`` 1, 5 and 25, is in ``test_env_plugin.py``."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from conftest import random_batch, tiny_config

from lerobot_fdp.policy import rollout_seeds
from lerobot_fdp.policy.episode_noise import EpisodeNoise
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

SHAPE = (16, 3)  # tiny_config's horizon and action dim


def frames(batch_size: int, seed: int = 0) -> dict:
    """One observation frame per sample (B, ...), as lerobot-eval passes them."""
    return {key: value[:, 0] for key, value in random_batch(batch_size, seed=seed).items() if key != "action"}


def rows(batch: dict, index: slice) -> dict:
    return {key: value[index] for key, value in batch.items()}


def policy() -> FDPPolicy:
    torch.manual_seed(0)
    fdp = FDPPolicy(tiny_config(priority="prop>vision,env-state", n_action_steps=4))
    return fdp.eval()


def draw(noise: EpisodeNoise, observations: dict, chunks: int = 1) -> list[torch.Tensor]:
    batch = next(iter(observations.values())).shape[0]
    return [noise.draw(observations, (batch, *SHAPE), "cpu") for _ in range(chunks)]


def test_an_episode_draws_the_same_noise_at_any_batch_size_and_position():
    """Seeded or keyed by its first observation, row i of a batch of 5 draws bit for bit what the same
    episode draws alone or in a batch of 2 at another position; chunks and episodes differ."""
    observations = frames(5)
    for seeds in (list(range(100, 105)), None):
        together = EpisodeNoise()
        together.expect(seeds)
        together.reset()
        batched = draw(together, observations, chunks=3)  # 3 x (5, H, A)
        for row in range(5):
            alone = EpisodeNoise()
            alone.expect(None if seeds is None else [seeds[row]])
            alone.reset()
            for chunk, noise in enumerate(draw(alone, rows(observations, slice(row, row + 1)), chunks=3)):
                assert torch.equal(noise[0], batched[chunk][row])
        pair = EpisodeNoise()
        pair.expect(None if seeds is None else seeds[3:1:-1])  # rows 3 and 2, swapped
        pair.reset()
        swapped = draw(pair, rows(observations, [3, 2]))[0]
        assert torch.equal(swapped[0], batched[0][3]) and torch.equal(swapped[1], batched[0][2])
        assert not torch.equal(batched[0], batched[1])  # the next chunk draws new noise
        assert not torch.equal(batched[0][0], batched[0][1])  # so does the next episode
        assert abs(torch.cat(batched).std().item() - 1.0) < 0.05


def test_seeds_decide_the_noise_not_the_observations():
    noise = EpisodeNoise()
    noise.expect([7, 7])
    noise.reset()
    same_seed = draw(noise, frames(2))[0]
    assert torch.equal(same_seed[0], same_seed[1])  # one seed, different observations: the same noise
    noise.expect([7, 7])
    noise.reset()
    assert torch.equal(draw(noise, frames(2, seed=1))[0], same_seed)
    noise.reset()  # the seeds were for one batch of episodes: now keyed by the observations
    assert not torch.equal(draw(noise, frames(2))[0], same_seed)
    with pytest.raises(ValueError, match="non-negative"):
        noise.expect([3, -1])


def test_a_chunk_of_another_batch_size_without_a_reset_is_refused():
    noise = EpisodeNoise()
    noise.reset()
    draw(noise, frames(3))
    with pytest.raises(ValueError, match=r"3 episodes were started but this chunk has 2 samples: call policy.reset\(\)"):
        draw(noise, frames(2))


def test_select_action_leaves_the_global_rngs_alone_and_acts_the_same_alone_or_batched():
    """The actions of row i of a batch of 4 over three chunks equal the same episode's alone (to the
    float32 rounding of a batched matmul), and no global RNG moves."""
    fdp, observations = policy(), frames(4)
    torch.manual_seed(1), np.random.seed(1), random.seed(1)
    states = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()
    fdp.reset()
    batched = torch.stack([fdp.select_action(dict(observations)) for _ in range(12)], dim=1)  # (4, 12, A)
    assert torch.equal(torch.get_rng_state(), states[0])
    assert np.array_equal(np.random.get_state()[1], states[1]) and random.getstate() == states[2]
    for row in (0, 3):
        torch.manual_seed(1000 + row)  # the global RNG's state must not matter
        fdp.reset()
        alone = torch.stack([fdp.select_action(rows(observations, slice(row, row + 1))) for _ in range(12)], dim=1)
        torch.testing.assert_close(alone[0], batched[row], rtol=0, atol=1e-5)
    assert (batched[0] - batched[1]).abs().max() > 0.1  # two episodes act differently


def test_lerobot_eval_rollout_hands_the_episodes_seeds_to_an_fdp_policy():
    """LeRobot's own ``rollout``, wrapped for FDP runs, gives the policy the seeds before its reset: the
    noise is the seeds', and another policy passes through unchanged."""
    from lerobot.scripts import lerobot_eval

    fdp = policy()  # constructing an FDP policy installs the wrapper
    assert lerobot_eval.rollout._fdp_wraps is not None
    seen = {}

    def reset_then_draw():
        seen["keys"] = None if fdp.episode_noise._expected is None else list(fdp.episode_noise._expected)

    fdp.reset = reset_then_draw  # stop the real rollout at its first call: the policy's reset
    with pytest.raises(Exception):  # noqa: B017  (no env: LeRobot's rollout fails right after the reset)
        lerobot_eval.rollout(None, fdp, None, None, None, None, seeds=[5, 6, 7])
    assert seen == {"keys": [5, 6, 7]}
    rollout_seeds.uninstall()
    assert not hasattr(lerobot_eval.rollout, "_fdp_wraps")
    assert rollout_seeds.install() and lerobot_eval.rollout._fdp_wraps is not None


def test_the_wrapper_stays_off_when_switched_off(monkeypatch):
    from lerobot.scripts import lerobot_eval

    policy()
    monkeypatch.setenv(rollout_seeds.ENV_SWITCH, "0")
    assert not rollout_seeds.install() and not hasattr(lerobot_eval.rollout, "_fdp_wraps")
    monkeypatch.delenv(rollout_seeds.ENV_SWITCH)
    assert rollout_seeds.install()
