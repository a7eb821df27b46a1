"""A resumed run's data order under accelerate: the order lerobot-train would have continued with."""

import pytest
import torch
from accelerate import Accelerator
from lerobot.datasets.sampler import EpisodeAwareSampler, compute_sampler_state

from lerobot_fdp.datasets import resume_epoch

EPISODES = ([0, 30, 55], [30, 55, 90])  # from/to indices: 90 frames, 3 uneven episodes
BATCH, DROP_LAST_FRAMES = 8, 4  # 78 sampled frames: 10 batches an epoch, the last one of 6


class Frames(torch.utils.data.Dataset):
    def __len__(self):
        return EPISODES[1][-1]

    def __getitem__(self, index):
        return index


def batches(steps: int, resume_at: int = 0) -> list[list[int]]:
    """The frame indices of training steps ``resume_at`` .. ``steps - 1``, as lerobot-train builds its
    loader: the sampler restored to ``resume_at`` (when > 0), then ``accelerator.prepare``-d and cycled."""
    sampler = EpisodeAwareSampler(*EPISODES, drop_n_last_frames=DROP_LAST_FRAMES, shuffle=True, seed=1000)
    if resume_at:
        sampler.load_state_dict(compute_sampler_state(resume_at, len(sampler), BATCH, 1))
    loader = Accelerator(cpu=True).prepare(torch.utils.data.DataLoader(Frames(), batch_size=BATCH, sampler=sampler))
    out = []
    while len(out) < steps - resume_at:
        out += [batch.tolist() for batch in loader][: steps - resume_at - len(out)]
    return out


@pytest.fixture
def lerobots_own():
    resume_epoch.uninstall()
    yield
    resume_epoch.install()


@pytest.fixture
def fdp_run():
    """The methods an FDP run gets (an ``FDPConfig`` installs them)."""
    assert resume_epoch.install()


@pytest.mark.parametrize("resume_at", [3, 10, 14, 27])  # inside epoch 0, at the start of 1, inside 1 and 2
def test_a_resumed_loader_continues_the_uninterrupted_order_across_epochs(fdp_run, resume_at):
    uninterrupted = batches(40)
    assert [len(b) for b in uninterrupted[:10]] == [8] * 9 + [6]
    assert len({tuple(sorted(i for batch in uninterrupted[e * 10:(e + 1) * 10] for i in batch)) for e in range(3)}) == 1  # each epoch: every frame once
    assert uninterrupted[:10] != uninterrupted[10:20]  # ...in its own order
    assert batches(40, resume_at) == uninterrupted[resume_at:]


def test_lerobots_own_methods_replay_epoch_0_after_a_resume_in_a_later_epoch(lerobots_own):
    uninterrupted = batches(30)
    resumed = batches(30, 14)
    assert resumed[0] == uninterrupted[4] != uninterrupted[14]  # epoch 0's order from the saved offset
    assert resumed[6:16] == uninterrupted[10:20]  # and every later epoch one behind
    assert batches(30, 3) == uninterrupted[3:]  # a resume inside epoch 0 happens to be exact


def test_constructing_an_fdp_config_installs_it_and_the_environment_switches_it_off(monkeypatch):
    from lerobot_fdp.policy import FDPConfig

    resume_epoch.uninstall()
    FDPConfig(device="cpu")
    assert EpisodeAwareSampler.set_epoch is resume_epoch.set_epoch
    assert EpisodeAwareSampler.load_state_dict is resume_epoch.load_state_dict
    monkeypatch.setenv(resume_epoch.ENV_SWITCH, "0")
    try:
        assert not resume_epoch.install()
        FDPConfig(device="cpu")
        assert EpisodeAwareSampler.set_epoch is resume_epoch._lerobot_set_epoch
        assert EpisodeAwareSampler.load_state_dict is resume_epoch._lerobot_load_state_dict
    finally:
        monkeypatch.delenv(resume_epoch.ENV_SWITCH)
        assert resume_epoch.install()


def test_another_lerobot_release_keeps_lerobots_methods(monkeypatch):
    import lerobot

    monkeypatch.setattr(lerobot, "__version__", "0.7.0")
    try:
        assert not resume_epoch.install()
        assert EpisodeAwareSampler.set_epoch is resume_epoch._lerobot_set_epoch
        assert EpisodeAwareSampler.load_state_dict is resume_epoch._lerobot_load_state_dict
    finally:
        monkeypatch.setattr(lerobot, "__version__", "0.6.1")
        assert resume_epoch.install()
