"""The keyed draws of training and validation: a function of the frame (and step) alone, vectorised,
statistically what they stand for, and never touching the global RNG."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import random_batch, tiny_config

from lerobot_fdp.policy import draws
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

FRAMES = [(0, 7), (0, 8), (1, 7), (0, 123456)]


def test_a_frames_training_draws_do_not_depend_on_its_batch_or_position():
    actions = torch.zeros(4, 16, 3)
    noise, timesteps, drops = draws.training_draws(actions, 100, seed=5, step=3, keys=FRAMES)
    shuffled = [FRAMES[i] for i in (2, 0, 3, 1)]
    noise2, timesteps2, drops2 = draws.training_draws(actions, 100, seed=5, step=3, keys=shuffled)
    order = torch.tensor([2, 0, 3, 1])
    assert torch.equal(noise2, noise[order]) and torch.equal(timesteps2, timesteps[order])
    assert torch.equal(drops2, drops[order])
    alone = draws.training_draws(actions[:1], 100, seed=5, step=3, keys=FRAMES[2:3])
    assert torch.equal(alone[0][0], noise[2]) and alone[1].item() == timesteps[2].item()
    # Another step, seed, frame or dataset: other draws.
    for seed, step in ((5, 4), (6, 3)):
        assert not torch.equal(draws.training_draws(actions, 100, seed=seed, step=step, keys=FRAMES)[0], noise)
    assert not torch.equal(noise[0], noise[2]) and not torch.equal(noise[0], noise[1])


def test_the_draws_are_distributed_as_they_stand_for():
    keys = [(0, frame) for frame in range(4096)]
    noise, timesteps, drops = draws.training_draws(torch.zeros(4096, 16, 4), 100, seed=1, step=0, keys=keys)
    values = noise.double().flatten()  # 262144 normals
    assert abs(values.mean()) < 0.01 and abs(values.std() - 1) < 0.01
    assert abs(((values.abs() < 1.0).double().mean()) - math.erf(1 / math.sqrt(2))) < 0.005  # 68.3% within 1 sd
    per_sample = noise.flatten(1)  # neighbouring frames' noise uncorrelated
    assert abs(torch.corrcoef(torch.stack([per_sample[:-1].flatten(), per_sample[1:].flatten()]))[0, 1]) < 0.01
    assert timesteps.min() == 0 and timesteps.max() == 99
    counts = torch.bincount(timesteps, minlength=100).double()
    assert counts.std() / counts.mean() < 0.2  # ~41 per bin, Poisson-like spread
    assert abs(drops.mean() - 0.5) < 0.02 and 0 <= drops.min() and drops.max() < 1


def test_uniforms_of_a_key_are_a_stream():
    keys = draws.hashed_keys(np.arange(3))
    first = draws.uniforms(keys, 5)
    assert np.array_equal(draws.uniforms(keys, 8)[:, :5], first)  # more outputs extend the stream
    assert len(np.unique(first)) == first.size


def test_validation_draws_are_a_function_of_the_frame():
    actions = torch.zeros(3, 16, 3)
    noise, timesteps, drops = draws.validation_draws(actions, 100, FRAMES[:3])
    noise2, timesteps2, drops2 = draws.validation_draws(actions[:2], 100, FRAMES[1:3])
    assert torch.equal(noise2, noise[1:]) and torch.equal(timesteps2, timesteps[1:]) and torch.equal(drops2, drops[1:])
    training = draws.training_draws(actions, 100, seed=draws.VALIDATION_SEED, step=0, keys=FRAMES[:3])[0]
    assert not torch.equal(training, noise)  # held-out frames have their own stream
    with pytest.raises(ValueError, match="non-negative"):
        draws.validation_draws(actions[:1], 100, [(0, -1)])


def test_cfg_validation_loss_is_the_same_every_round_and_leaves_the_global_rng_alone():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="cfg", cfg_drop_prob=0.5))
    held_out = random_batch(batch_size=8, seed=3)
    held_out["index"] = torch.arange(40, 48)
    without_index = {key: value for key, value in held_out.items() if key != "index"}
    for batch in (held_out, without_index):
        state = torch.get_rng_state()
        first = policy.validation_loss([batch])
        torch.manual_seed(99)
        second = policy.validation_loss([batch])
        torch.set_rng_state(state)
        policy.validation_loss([batch])
        assert first == second
        assert torch.equal(torch.get_rng_state(), state)  # scoring drew nothing from the global RNG


def test_a_training_step_leaves_the_global_rng_alone():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="cfg", crop_shape=(28, 28))).train()
    batch = random_batch(batch_size=4)
    batch["index"] = torch.arange(4)
    state = torch.get_rng_state()
    policy.forward(batch)
    assert torch.equal(torch.get_rng_state(), state)
