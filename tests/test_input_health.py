"""What counts as a failed input, per sample: a batch acts per sample as each sample alone does, every
failure of every sample is reported, a missing prioritised input raises at once, and a constant frame
of a kind the policy was trained on is a legitimate input."""

from __future__ import annotations

import copy
import logging

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config
from test_chained_priorities import chain, perturbed

from lerobot_fdp.policy.input_health import CONSTANT, FROZEN, NON_FINITE, InputMonitor
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

STATE, ENV, IMAGE = "observation.state", "observation.environment_state", "observation.images.top"
PRIORITY = "prop,env-state>vision"


def window(batch_size=2, seed=0):
    return {key: value for key, value in random_batch(batch_size=batch_size, seed=seed).items() if key != "action"}


def chunk(policy, batch, noise):
    return policy.predict_action_chunk(batch, noise=noise.clone())


def test_a_chained_batch_gives_each_sample_what_it_gives_alone(tmp_path):
    """Sample 0 a NaN camera (group 2), sample 1 a NaN env-state (group 1): each sample's chunk in the
    batch is the one it gets alone: level 1 for sample 0, the base for sample 1."""
    base, level1, level2 = chain(tmp_path)
    perturbed(level2.model.residual, seed=9)
    observations = window()
    observations[IMAGE][0, -1, 0, 3, 3] = float("nan")
    observations[ENV][1, 0, 1] = float("nan")
    noise = torch.randn(2, 16, ACTION_DIM, generator=torch.Generator().manual_seed(4))
    together = chunk(level2, observations, noise)
    for sample, lower in ((0, level1), (1, base)):
        alone = {key: value[sample : sample + 1] for key, value in observations.items()}
        by_itself = chunk(level2, alone, noise[sample : sample + 1])
        torch.testing.assert_close(together[sample : sample + 1], by_itself, rtol=0, atol=1e-6)
        # Alone, the sample is the lower level's, which never reads the failed input.
        torch.testing.assert_close(by_itself, chunk(lower, alone, noise[sample : sample + 1]), rtol=0, atol=1e-6)


def test_every_failure_of_every_sample_is_reported():
    monitor = InputMonitor([IMAGE], [IMAGE], frozen_steps=2)
    frames = window(batch_size=3)[IMAGE]  # (3, 2, 3, 32, 32)
    frames[1, -1] = 0.0  # sample 1: a black frame
    frozen = frames.clone()
    monitor.observe({IMAGE: frozen[:, -1]})
    frozen[:2, -1] += 0.01  # samples 0 and 1 move; sample 2 shows the same frame twice
    monitor.observe({IMAGE: frozen[:, -1]})
    frames[0, -1, 0, 0, 0] = float("nan")  # sample 0: NaN
    frames[2, -1] = frozen[2, -1]
    frames[2, 0] = 0.25  # ... and a constant frame in sample 2's window too
    failures = monitor.check({IMAGE: frames}, 3, "cpu")
    assert failures.failed.tolist() == [True, True, True]
    reasons = {reason: mask.tolist() for reason, mask in failures.reasons[IMAGE].items()}
    assert reasons == {NON_FINITE: [True, False, False], CONSTANT: [False, True, True], FROZEN: [False, False, True]}


@pytest.mark.parametrize("mode", ["base", "error", "ignore"])
def test_a_prioritised_input_that_disappears_raises_in_select_action(mode):
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority=PRIORITY, n_action_steps=4)).eval()  # a base: every input prioritised
    residual = FDPPolicy(tiny_config(priority=PRIORITY, phase="cfg", on_deprioritized_failure=mode)).eval()
    for candidate in (policy, residual):
        frames = [{key: value[:, t] for key, value in window(batch_size=1).items()} for t in range(2)]
        candidate.select_action(frames[0])  # a chunk of actions queued
        without_state = {key: value for key, value in frames[1].items() if key != STATE}
        for _ in range(3):  # every call, not only the next chunk's
            with pytest.raises(KeyError, match=f"Observation '{STATE}' is missing.*prioritised input has no fallback"):
                candidate.select_action(without_state)
        with pytest.raises(KeyError, match=f"Observation '{STATE}' is missing"):
            candidate.predict_action_chunk(without_state)  # single frames, as LeRobot's async server passes


def test_a_deprioritised_input_missing_under_error_mode_raises_naming_the_flag():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority=PRIORITY, phase="cfg", on_deprioritized_failure="error")).eval()
    frame = {key: value[:, -1] for key, value in window(batch_size=1).items() if key != IMAGE}
    with pytest.raises(KeyError, match=f"'{IMAGE}' is missing.*on_deprioritized_failure=error needs it"):
        policy.select_action(frame)


def _train_residual(base_dir, images: torch.Tensor, steps: int = 2, **config) -> FDPPolicy:
    """A residual trained for a few steps on batches whose camera shows ``images`` (B, T, C, H, W)."""
    torch.manual_seed(1)
    policy = FDPPolicy(tiny_config(priority=PRIORITY, phase="residual", base_path=str(base_dir), use_ema=False,
                                   **config)).train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    for step in range(steps):
        batch = random_batch(batch_size=images.shape[0], seed=step)
        batch[IMAGE] = images
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    with torch.no_grad():
        for p in policy.model.residual.parameters():
            p.add_(0.05 * torch.randn_like(p))  # a residual that visibly changes the chunk
    return policy.eval()


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("health") / "base"
    perturbed(FDPPolicy(tiny_config(priority=PRIORITY)), seed=0).save_pretrained(path)
    return path


def uniform(levels, shape=(2, 3, 32, 32)) -> torch.Tensor:
    """Frames each one value (per sample), as a uniform scene shows: (B, T, C, H, W)."""
    return torch.stack([torch.full(shape, level) for level in levels])


def test_a_constant_frame_like_the_training_frames_is_acted_on(base_dir, tmp_path, caplog):
    """Trained on a uniform scene (frames 0.2 .. 0.8 everywhere), a grey frame (0.5) is a legitimate
    input, after a save and reload too; a black frame (0.0, never trained on) still falls back."""
    policy = _train_residual(base_dir, uniform([0.2, 0.8, 0.4, 0.6]))
    policy.save_pretrained(tmp_path / "fdp")
    policy = FDPPolicy.from_pretrained(tmp_path / "fdp").eval()
    noise = torch.randn(1, 16, ACTION_DIM)
    grey = {**window(batch_size=1), IMAGE: uniform([0.5])}
    base_alone = FDPPolicy(copy.deepcopy(policy.config)).eval()
    base_alone.load_state_dict(policy.state_dict())
    base_alone.config.residual_scale = 0.0
    with caplog.at_level(logging.WARNING):
        acted = chunk(policy, grey, noise)
    assert policy.monitor.episode["fallback_chunks"] == 0 and "failed (constant)" not in caplog.text
    assert (acted - chunk(base_alone, grey, noise)).abs().max() > 1e-3  # the residual acted
    black = {**grey, IMAGE: uniform([0.0])}
    chunk(policy, black, noise)
    assert policy.monitor.episode["fallback_chunks"] == 1 and "failed (constant)" in caplog.text


def test_a_black_frame_on_a_textured_scene_still_falls_back(base_dir):
    textured = torch.rand(4, 2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    policy = _train_residual(base_dir, textured)
    assert float(policy.constant_frames.seen_0) == 0.0
    for level in (0.0, 0.5):
        chunk(policy, {**window(batch_size=1), IMAGE: uniform([level])}, torch.randn(1, 16, ACTION_DIM))
    assert policy.monitor.episode["fallback_chunks"] == 2


def test_the_constant_check_modes(base_dir):
    grey = {**window(batch_size=1), IMAGE: uniform([0.5])}
    noise = torch.randn(1, 16, ACTION_DIM)
    trained = uniform([0.2, 0.8])
    counts = {}
    for mode in ("unseen", "any", "off"):
        policy = _train_residual(base_dir, trained, steps=1, constant_input_check=mode)
        chunk(policy, grey, noise)
        counts[mode] = policy.monitor.episode["fallback_chunks"]
    assert counts == {"unseen": 0, "any": 1, "off": 0}
    with pytest.raises(ValueError, match="--policy.constant_input_check='sometimes' is not one of unseen, any, off"):
        tiny_config(constant_input_check="sometimes")


@pytest.mark.slow  # two processes
def test_what_the_cameras_showed_is_shared_between_processes(tmp_path):
    """Two gloo processes, one sees a uniform frame and the other textured ones: after ``update`` both
    records hold it."""
    import torch.multiprocessing as mp

    mp.spawn(_sync_worker, args=(str(tmp_path / "init"),), nprocs=2, join=True)


def _sync_worker(rank: int, init_file: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        policy = FDPPolicy(tiny_config(priority=PRIORITY, phase="cfg")).train()
        batch = random_batch(batch_size=2, seed=rank)
        if rank == 1:
            batch[IMAGE] = uniform([0.3, 0.7])
        policy.forward(batch)
        policy.update()
        record = policy.constant_frames
        assert float(record.seen_0) == 1.0, rank
        assert torch.allclose(record.low_0, torch.full((3,), 0.3)) and torch.allclose(record.high_0, torch.full((3,), 0.7))
    finally:
        dist.destroy_process_group()
