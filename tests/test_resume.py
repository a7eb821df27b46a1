"""Resuming: the raw weights, the EMA shadow and the training-draw state are part of what
``lerobot-train --resume=true`` restores, so an interrupted run ends where an uninterrupted one does."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from conftest import TINY_FLAGS, random_batch, tiny_config
from huggingface_hub import HfApi, RepoUrl
from safetensors import safe_open
from safetensors.torch import load_file

from lerobot_fdp.policy.modeling_fdp import TRAINING_STATE_FILE, FDPPolicy

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
PRIORITY = "--policy.priority=prop>vision,env-state"
# Batch 16 over 4 x (24 - 7) = 68 sampled frames: 5 steps an epoch. Interrupted inside epoch 1 (where
# LeRobot 0.6.1 alone resumes with epoch 0's order: lerobot_fdp.datasets.resume_epoch) and crossing into epoch 2.
STEPS, INTERRUPTED_AT = 12, 7


def trained(policy: FDPPolicy, steps: int = 3) -> FDPPolicy:
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    policy.train()
    for step in range(steps):
        batch = random_batch(seed=step)
        batch["index"] = torch.arange(4) + 4 * step  # as a LeRobot batch: keyed training draws
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    return policy


def trainable(policy: FDPPolicy) -> dict[str, torch.Tensor]:
    return {name: p.detach().clone() for name, p in policy.model.named_parameters() if p.requires_grad}


def test_the_training_state_round_trips_and_inference_loads_the_ema_weights_alone(tmp_path):
    torch.manual_seed(0)
    policy = trained(FDPPolicy(tiny_config(priority="prop>vision", ema_decay=0.9)))
    raw = trainable(policy)
    policy.eval()
    ema = trainable(policy)
    policy.save_pretrained(tmp_path / "ckpt")

    inference = FDPPolicy.from_pretrained(tmp_path / "ckpt")  # no training state: the EMA weights alone
    assert inference.lifecycle.ema is None
    assert all(torch.equal(ema[name], p) for name, p in inference.model.named_parameters() if p.requires_grad)

    resumed = FDPPolicy.from_pretrained(tmp_path / "ckpt", training_state=True)
    assert not resumed.training and all(torch.equal(ema[n], p) for n, p in trainable(resumed).items())
    resumed.train()  # train mode: the raw weights, and the EMA continues from its saved step
    assert all(torch.equal(raw[n], p) for n, p in trainable(resumed).items())
    assert resumed.lifecycle.ema.optimization_step == policy.lifecycle.ema.optimization_step == 2
    assert (resumed.lifecycle.steps, resumed.lifecycle.draw_seed) == (policy.lifecycle.steps, policy.lifecycle.draw_seed)
    policy.train()
    trained(policy, steps=2)
    trained(resumed, steps=2)
    assert all(torch.equal(a, b) for a, b in zip(trainable(policy).values(), trainable(resumed).values(), strict=True))


def test_a_residual_saves_only_its_trainable_parameters(tmp_path):
    torch.manual_seed(0)
    FDPPolicy(tiny_config(priority="prop>vision")).save_pretrained(tmp_path / "base")
    fdp = trained(FDPPolicy(tiny_config(priority="prop>vision", phase="residual", base_path=str(tmp_path / "base"))))
    fdp.save_pretrained(tmp_path / "fdp")
    saved = load_file(tmp_path / "fdp" / TRAINING_STATE_FILE)
    names = {name for name, p in fdp.model.named_parameters() if p.requires_grad}
    assert names and all(name.startswith("residual.") for name in names)
    assert set(saved) == {f"raw.{n}" for n in names} | {f"ema.{n}" for n in names}


def test_a_hub_upload_leaves_the_training_state_out(tmp_path, monkeypatch):
    uploaded = []
    monkeypatch.setattr(HfApi, "create_repo", lambda self, repo_id, **kw: RepoUrl(f"https://huggingface.co/{repo_id}"))
    monkeypatch.setattr(
        HfApi,
        "upload_folder",
        lambda self, *, folder_path, **kw: uploaded.extend(p.name for p in Path(folder_path).iterdir())
        or SimpleNamespace(repo_url=RepoUrl("https://huggingface.co/someone/fdp")),
    )
    policy = trained(FDPPolicy(tiny_config(priority="prop>vision", repo_id="someone/fdp")))
    import lerobot.common.train_utils as train_utils

    if hasattr(train_utils, "publish_trained_model"):  # after 0.6.1: what lerobot-train calls, push_to_hub
        policy.push_to_hub("someone/fdp")
    else:  # LeRobot 0.6.1's lerobot-train --policy.push_to_hub
        cfg = SimpleNamespace(dataset=SimpleNamespace(repo_id="local/tiny"), save_pretrained=lambda path: None)
        policy.push_model_to_hub(cfg)
    assert "model.safetensors" in uploaded and TRAINING_STATE_FILE not in uploaded
    policy.save_pretrained(tmp_path / "ckpt")  # a checkpoint still holds it
    assert (tmp_path / "ckpt" / TRAINING_STATE_FILE).is_file()


def train(dataset, output_dir, *flags):
    command = [
        str(BIN / "lerobot-train"),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        "--policy.type=fdp",
        "--policy.push_to_hub=false",
        *TINY_FLAGS,
        f"--steps={STEPS}",
        "--batch_size=16",
        f"--save_freq={INTERRUPTED_AT}",
        "--log_freq=4",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *flags,
    ]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout + result.stderr


def interrupted_and_resumed(run: Path, tmp_path: Path, keep_training_state: bool = True) -> tuple[Path, str]:
    """The run as a crash after step ``INTERRUPTED_AT`` leaves it (its later checkpoints gone), then
    resumed with ``--resume=true`` from that checkpoint's train config. Returns the folder and the log."""
    copy = tmp_path / f"{run.name}_resumed{'' if keep_training_state else '_without_state'}"
    shutil.copytree(run, copy, symlinks=True)
    checkpoints = copy / "checkpoints"
    shutil.rmtree(checkpoints / f"{STEPS:06d}")
    (checkpoints / "last").unlink()
    (checkpoints / "last").symlink_to(f"{INTERRUPTED_AT:06d}")
    if not keep_training_state:  # a checkpoint written before the training state was saved
        (checkpoints / "last" / "pretrained_model" / TRAINING_STATE_FILE).unlink()
    log = subprocess.run(
        [
            str(BIN / "lerobot-train"),
            f"--config_path={checkpoints / 'last' / 'pretrained_model' / 'train_config.json'}",
            "--resume=true",
            f"--output_dir={copy}",  # the saved train config names the original run's folder
        ],
        capture_output=True, text=True, env=ENV, timeout=300,
    )
    assert log.returncode == 0, log.stderr[-3000:]
    output = log.stdout + log.stderr
    assert "Resuming data order at epoch 1, sample 32" in output
    assert (f"no {TRAINING_STATE_FILE}" in output) != keep_training_state
    return copy, output


def assert_same_end(run: Path, resumed: Path) -> None:
    """Bit-for-bit: the EMA weights (model.safetensors), the raw weights and EMA shadow, the step
    counters and AdamW's state at the end of the uninterrupted and the resumed run."""
    end = Path("checkpoints") / f"{STEPS:06d}"
    for name in ("pretrained_model/model.safetensors", f"pretrained_model/{TRAINING_STATE_FILE}",
                 "training_state/optimizer_state.safetensors"):
        ours, theirs = load_file(run / end / name), load_file(resumed / end / name)
        assert set(ours) == set(theirs) and ours, name
        different = [key for key in ours if not torch.equal(ours[key], theirs[key])]
        assert not different, f"{name}: {different[:5]}"
    state = Path("pretrained_model") / TRAINING_STATE_FILE
    metadata = [safe_open(str(r / end / state), "pt").metadata() for r in (run, resumed)]
    assert metadata[0] == metadata[1] and metadata[0]["train_steps"] == str(STEPS)
    assert metadata[0]["ema_step"] == str(STEPS - 1)  # the EMA starts at the first update
    # The run did train after the interruption: the weights moved.
    before = load_file(run / "checkpoints" / f"{INTERRUPTED_AT:06d}" / "pretrained_model" / "model.safetensors")
    after = load_file(run / end / "pretrained_model" / "model.safetensors")
    assert any(not torch.equal(before[key], after[key]) for key in before)


@pytest.fixture(scope="module")
def base_run(tiny_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("resume") / "base"
    train(tiny_dataset, run, PRIORITY, "--policy.phase=base", "--policy.crop_shape=[28,28]")
    return run


@pytest.mark.slow
def test_a_resumed_base_run_ends_with_the_uninterrupted_runs_ema_weights(base_run, tmp_path):
    resumed, _ = interrupted_and_resumed(base_run, tmp_path)
    assert_same_end(base_run, resumed)
    # Without the training state (the behaviour before it was saved) the resumed run diverges.
    stateless, _ = interrupted_and_resumed(base_run, tmp_path, keep_training_state=False)
    end = Path("checkpoints") / f"{STEPS:06d}" / "pretrained_model" / "model.safetensors"
    ours, theirs = load_file(base_run / end), load_file(stateless / end)
    assert any(not torch.equal(ours[key], theirs[key]) for key in ours)


@pytest.mark.slow
def test_a_resumed_residual_run_ends_with_the_uninterrupted_runs_ema_weights(base_run, tiny_dataset, tmp_path):
    fdp = tmp_path / "fdp"
    base_checkpoint = base_run / "checkpoints" / f"{STEPS:06d}"
    train(tiny_dataset, fdp, PRIORITY, "--policy.phase=residual", f"--policy.base_path={base_checkpoint}")
    resumed, _ = interrupted_and_resumed(fdp, tmp_path)
    assert_same_end(fdp, resumed)
    config = json.loads((resumed / "checkpoints" / f"{STEPS:06d}" / "pretrained_model" / "config.json").read_text())
    assert config["phase"] == "residual" and config["base_source"] == str(base_checkpoint)
