"""Graceful degradation: a failed de-prioritised input makes FDP act on its base alone (per sample,
per chunk), a failed prioritised input still raises, and --policy.residual_scale weighs the residual."""

from __future__ import annotations

import logging

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config

from lerobot_fdp.policy.modeling_fdp import FDPPolicy

PRIORITY = "prop,env-state>vision"  # the camera is the de-prioritised input
CAMERA = "observation.images.top"
OBS_KEYS = ("observation.state", "observation.environment_state", CAMERA)


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    torch.manual_seed(0)
    base = FDPPolicy(tiny_config(priority=PRIORITY))
    with torch.no_grad():
        for p in base.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("fallback") / "base"
    base.save_pretrained(path)
    return path


def residual(base_dir, composition="blockwise", **config):
    """A residual policy over the saved base, its residual perturbed so that it changes the chunk."""
    torch.manual_seed(1)
    policy = FDPPolicy(tiny_config(priority=PRIORITY, phase="residual", composition=composition,
                                   base_path=str(base_dir), **config))
    with torch.no_grad():
        for p in policy.model.residual.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy.eval()


def window(batch_size=2, seed=0):
    return {key: value for key, value in random_batch(batch_size=batch_size, seed=seed).items() if key in OBS_KEYS}


def chunk(policy, batch, seed=3):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(next(iter(batch.values())).shape[0], policy.config.horizon, ACTION_DIM, generator=g)
    return policy.predict_action_chunk(batch, noise=noise)


@pytest.mark.parametrize("composition", ["blockwise", "output", "poco"])
def test_residual_scale_zero_is_the_base_and_one_the_composition(base_dir, composition):
    batch = window()
    composed = chunk(residual(base_dir, composition), batch)
    base_alone = chunk(residual(base_dir, composition, residual_scale=0.0), batch)
    half = chunk(residual(base_dir, composition, residual_scale=0.5), batch)
    base_policy = FDPPolicy.from_pretrained(base_dir).eval()
    assert torch.allclose(base_alone, chunk(base_policy, batch), atol=1e-5)
    assert (composed - base_alone).abs().max() > 1e-2  # the residual matters
    assert (half - base_alone).abs().max() > 1e-3 and (half - composed).abs().max() > 1e-3


def test_cfg_residual_scale_zero_is_the_prioritised_condition():
    """cfg samples (1 + w) eps(all) - w eps(prioritised); scale 0 leaves eps(prioritised), which is
    the w = -1 case of the same formula."""
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority=PRIORITY, phase="cfg", cfg_weight=0.5)).eval()
    batch = window()
    scaled = chunk(policy, batch)
    policy.config.residual_scale = 0.0
    prioritised = chunk(policy, batch)
    policy.config.residual_scale, policy.config.cfg_weight = 1.0, -1.0
    assert torch.allclose(prioritised, chunk(policy, batch), atol=1e-6)
    assert (scaled - prioritised).abs().max() > 1e-3


@pytest.mark.parametrize("failure", ["black", "constant", "nan", "inf"])
def test_a_failed_camera_sample_acts_on_the_base_and_the_others_do_not(base_dir, failure):
    batch = window()
    broken = {key: value.clone() for key, value in batch.items()}
    value = {"black": 0.0, "constant": 0.37, "nan": float("nan"), "inf": float("inf")}[failure]
    if failure in ("nan", "inf"):
        broken[CAMERA][1, -1, 0, 5, 5] = value  # one pixel of the newest frame of sample 1
    else:
        broken[CAMERA][1, -1] = value  # the whole newest frame of sample 1
    policy = residual(base_dir)
    out = chunk(policy, broken)
    assert policy.monitor.episode["fallback_chunks"] == 1 and policy.monitor.episode["chunks"] == 2
    composed, base_alone = chunk(policy, batch), chunk(residual(base_dir, residual_scale=0.0), batch)
    assert torch.equal(out[0], composed[0])  # sample 0 is healthy: the composition, bit for bit
    assert torch.allclose(out[1], base_alone[1], atol=1e-5)  # sample 1: the base alone


def test_a_missing_camera_falls_back_through_select_action(base_dir, caplog):
    policy = residual(base_dir, n_action_steps=2)
    frames = [{key: value[:, t] for key, value in window(batch_size=1).items()} for t in range(2)]
    without = [{k: v for k, v in frame.items() if k != CAMERA} for frame in frames]
    with caplog.at_level(logging.WARNING):
        for frame in [frames[0], without[1], without[0], without[1]]:  # the camera goes at the 2nd step
            action = policy.select_action(frame)
            assert action.shape == (1, ACTION_DIM) and torch.isfinite(action).all()
    assert policy.monitor.episode["fallback_chunks"] == 1  # the second chunk, sampled at step 3
    warnings = [r.getMessage() for r in caplog.records if "failed (missing)" in r.getMessage()]
    assert len(warnings) == 1 and CAMERA in warnings[0] and "base alone" in warnings[0]


def test_each_failure_is_logged_once_per_episode_and_summarised_at_reset(base_dir, caplog):
    policy = residual(base_dir)
    batch = window(batch_size=1)
    batch[CAMERA][:] = 0.0
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            chunk(policy, batch)
        policy.reset()
        chunk(policy, batch)
    messages = [r.getMessage() for r in caplog.records]
    assert sum("failed (constant)" in m for m in messages) == 2  # once in each episode
    assert "FDP fallback: 3 of 3 chunks acted on the base alone (observation.images.top: constant x3)" in messages
    assert policy.monitor.total["fallback_chunks"] == 4


def test_a_frozen_camera_falls_back_after_frozen_input_steps(base_dir):
    policy = residual(base_dir, n_action_steps=1, frozen_input_steps=4)
    frame = {key: value[:, -1] for key, value in window(batch_size=1).items()}
    for step in range(6):  # the same frame: identical for 1, 2, 3, 4, ... observations
        policy.select_action(frame)
        assert policy.monitor.episode["fallback_chunks"] == max(0, step - 2)
    moving = {**frame, CAMERA: frame[CAMERA] + 0.01}
    policy.select_action(moving)  # a new frame: healthy again
    assert policy.monitor.episode["fallback_chunks"] == 3
    by_default = residual(base_dir, n_action_steps=1)  # off by default: simulated cameras repeat frames
    for _ in range(40):
        by_default.select_action(frame)
    assert by_default.monitor.episode["fallback_chunks"] == 0


def test_error_mode_raises_naming_the_key_and_the_reason(base_dir):
    policy = residual(base_dir, on_deprioritized_failure="error")
    batch = window()
    batch[CAMERA][0] = 0.0
    with pytest.raises(ValueError, match=r"De-prioritised input 'observation.images.top' failed \(constant\)"):
        chunk(policy, batch)


def test_ignore_mode_acts_on_the_blank_frame(base_dir):
    """The paper's FDP: the blank frame reaches the residual (the chunk differs from the base's)."""
    batch = window()
    batch[CAMERA][:] = 0.0
    ignored = chunk(residual(base_dir, on_deprioritized_failure="ignore"), batch)
    base_alone = chunk(residual(base_dir), batch)
    assert (ignored - base_alone).abs().max() > 1e-3


@pytest.mark.parametrize("mode", ["base", "error", "ignore"])
def test_a_failed_prioritised_input_raises_in_every_mode(base_dir, mode):
    policy = residual(base_dir, on_deprioritized_failure=mode)
    batch = window()
    batch["observation.state"][0, -1, 0] = float("nan")
    with pytest.raises(ValueError, match="'observation.state' contains NaN or inf"):
        chunk(policy, batch)
    del batch["observation.state"]
    with pytest.raises(KeyError, match="Observation 'observation.state' is missing"):
        chunk(policy, batch)


def test_dp_dit_acts_on_a_blank_image():
    """One group: no de-prioritised input, no base to fall back to: a blank frame is acted on."""
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop,env-state,vision")).eval()
    batch = window()
    batch[CAMERA][:] = 0.0
    assert torch.isfinite(chunk(policy, batch)).all()
    assert policy.monitor.episode["chunks"] == 0


@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ({"on_deprioritized_failure": "fallback"}, "--policy.on_deprioritized_failure='fallback' is not one of base, error, ignore"),
        ({"residual_scale": -0.5}, "--policy.residual_scale=-0.5 must be a finite number >= 0"),
        ({"residual_scale": float("nan")}, "--policy.residual_scale=nan must be a finite number >= 0"),
        ({"frozen_input_steps": 1}, "--policy.frozen_input_steps=1 must be an integer >= 2, or null"),
    ],
)
def test_bad_deployment_options_fail_naming_the_flag(override, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        tiny_config(**override)
