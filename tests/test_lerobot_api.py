"""What FDP relies on in LeRobot's saving and training engine, on 0.6.1 and on LeRobot's main branch (0.6.2):
``_save_pretrained`` with or without 0.6.1's ``state_dict``, checkpoint files written by the main process
only, hub uploads without the training state, and main's training flags FDP does not train under refused
before the first step. Every test runs on whichever LeRobot is installed (``scripts/test_against_lerobot_source.sh``
runs them on a source tree); the other API is simulated by replacing ``PreTrainedPolicy._save_pretrained``."""

from __future__ import annotations

import inspect
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from conftest import random_batch, tiny_config
from huggingface_hub import HfApi, RepoUrl
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors.torch import load_file
from test_checkpoint import trained

from lerobot_fdp.policy.modeling_fdp import TRAINING_STATE_FILE, FDPPolicy
from lerobot_fdp.policy.validation import VALIDATION_FILE

LEROBOT_SAVE = PreTrainedPolicy._save_pretrained
SAVE_TAKES_STATE_DICT = "state_dict" in inspect.signature(LEROBOT_SAVE).parameters  # LeRobot 0.6.1


def trained_and_validated(steps: int = 2) -> FDPPolicy:
    """A few steps with EMA and one held-out round, as lerobot-train runs them."""
    torch.manual_seed(0)
    policy = trained(FDPPolicy(tiny_config(priority="prop>vision,env-state", ema_decay=0.5)), steps=steps)
    policy.eval()
    policy.forward(random_batch(seed=7))  # a held-out round, closed (with its step) by train()
    policy.train()
    return policy


def main_branch_save(self, save_directory):
    """LeRobot main's signature: no ``state_dict``."""
    LEROBOT_SAVE(self, save_directory)


def release_save(self, save_directory, state_dict=None):
    """LeRobot 0.6.1's signature."""
    assert state_dict is None
    LEROBOT_SAVE(self, save_directory)


@pytest.mark.parametrize("lerobot_save", [main_branch_save, release_save], ids=["main-0.6.2", "release-0.6.1"])
def test_a_checkpoint_is_saved_with_either_lerobot_save_api(lerobot_save, monkeypatch, tmp_path):
    """The EMA weights in model.safetensors, the self-contained config, validation.json and the training
    state, whichever ``_save_pretrained`` signature the parent has."""
    policy = trained_and_validated()
    monkeypatch.setattr(PreTrainedPolicy, "_save_pretrained", lerobot_save)
    policy.save_pretrained(tmp_path / "ckpt")
    policy.eval()  # the EMA weights in
    saved = load_file(tmp_path / "ckpt" / "model.safetensors")
    assert all(torch.equal(saved[key], value) for key, value in policy.state_dict().items())
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["type"] == "fdp"
    assert json.loads((tmp_path / "ckpt" / VALIDATION_FILE).read_text())["step"] == 2
    assert (tmp_path / "ckpt" / TRAINING_STATE_FILE).is_file()
    assert not policy._saving_for_hub


def test_the_installed_lerobot_api_is_detected_from_its_signature():
    import lerobot

    from lerobot_fdp.policy import lerobot_api

    assert lerobot_api.SAVE_TAKES_STATE_DICT == SAVE_TAKES_STATE_DICT == (lerobot.__version__ == "0.6.1")


def test_only_the_main_process_writes_fdp_files(monkeypatch, tmp_path):
    """After 0.6.1 every process of a DDP run calls save_pretrained (LeRobot's parent writes on rank 0 only):
    validation.json and the training state are not written by another rank."""
    policy = trained_and_validated()
    with monkeypatch.context() as distributed:
        distributed.setattr(torch.distributed, "is_initialized", lambda: True)
        distributed.setattr(torch.distributed, "get_rank", lambda group=None: 1)
        policy.save_pretrained(tmp_path / "rank1")
    assert not (tmp_path / "rank1" / VALIDATION_FILE).exists()
    assert not (tmp_path / "rank1" / TRAINING_STATE_FILE).exists()
    policy.save_pretrained(tmp_path / "rank0")
    assert (tmp_path / "rank0" / VALIDATION_FILE).is_file() and (tmp_path / "rank0" / TRAINING_STATE_FILE).is_file()


def test_a_sharded_policy_saves_no_training_state(monkeypatch, tmp_path):
    """On LeRobot main, sharding is told by ``lerobot.distributed.checkpoint.is_sharded_module``; on 0.6.1,
    by a gathered ``state_dict`` given."""
    policy = trained_and_validated()
    if SAVE_TAKES_STATE_DICT:
        policy.save_pretrained(tmp_path / "ckpt", state_dict=policy.state_dict())
    else:
        from lerobot.distributed import checkpoint

        monkeypatch.setattr(checkpoint, "is_sharded_module", lambda module: True)
        policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "model.safetensors").is_file()
    assert not (tmp_path / "ckpt" / TRAINING_STATE_FILE).exists()


def test_a_hub_upload_holds_no_training_state(monkeypatch, tmp_path):
    """``push_to_hub``, which lerobot-train --policy.push_to_hub calls after 0.6.1, uploads the inference
    artefact: no fdp_training_state.safetensors (the later saves keep it)."""
    uploads = []

    def create_repo(self, repo_id, **kwargs):
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        uploads.append(sorted(p.name for p in Path(folder_path).rglob("*") if p.is_file()))
        url = f"https://huggingface.co/{repo_id}"
        return SimpleNamespace(repo_url=SimpleNamespace(url=url), commit_url=url, oid="0" * 40)

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    policy = trained_and_validated()
    policy.push_to_hub("someone/fdp-tiny")
    assert len(uploads) == 1 and "model.safetensors" in uploads[0], uploads
    assert TRAINING_STATE_FILE not in uploads[0]
    assert not policy._saving_for_hub
    policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / TRAINING_STATE_FILE).is_file()


REFUSED = [
    ("--ema.enable=true", r"--ema\.enable=true: FDP keeps its own EMA"),
    ("--parallelism.dp_shard=2", r"--parallelism\.dp_shard=2: FDP does not train sharded \(FSDP2, HSDP\)"),
    ("--parallelism.dp_shard=-1", r"--parallelism\.dp_shard=-1: FDP does not train sharded"),
    ("--accelerator.gradient_accumulation.steps=4",
     r"--accelerator\.gradient_accumulation\.steps=4: FDP counts a training step per forward pass"),
]


@pytest.mark.parametrize(("flag", "message"), REFUSED, ids=[flag for flag, _ in REFUSED])
def test_lerobot_train_flags_fdp_does_not_train_under_are_refused_before_the_first_step(flag, message, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--policy.type=fdp", flag])
    with pytest.raises(ValueError, match=message):
        FDPPolicy(tiny_config(priority="prop>vision,env-state"), dataset_stats={})
    FDPPolicy(tiny_config(priority="prop>vision,env-state"))  # not a training run: nothing to refuse


def test_a_config_file_that_enables_them_is_refused_too(monkeypatch, tmp_path):
    config = tmp_path / "train_config.json"
    config.write_text(json.dumps({"ema": {"enable": True}, "parallelism": {"dp_shard": 1}}))
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={config}", "--resume=true"])
    with pytest.raises(ValueError, match=rf"ema\.enable: True \(in --config_path={config}\): FDP keeps its own EMA"):
        FDPPolicy(tiny_config(priority="prop>vision,env-state"), dataset_stats={})
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={config}", "--ema.enable=false"])
    FDPPolicy(tiny_config(priority="prop>vision,env-state"), dataset_stats={})  # the command line wins


@pytest.mark.parametrize("flags", [[], ["--ema.enable=false"], ["--parallelism.dp_replicate=2"],
                                   ["--parallelism.dp_shard=1", "--accelerator.gradient_accumulation.steps=1"]])
def test_ddp_and_the_defaults_are_accepted(flags, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--policy.type=fdp", *flags])
    FDPPolicy(tiny_config(priority="prop>vision,env-state"), dataset_stats={})


@pytest.mark.slow  # lerobot-train as a subprocess
@pytest.mark.parametrize("flag", ["--ema.enable=true", "--accelerator.gradient_accumulation.steps=2"])
def test_lerobot_train_refuses_them_before_the_first_step(flag, tiny_dataset, tmp_path):
    """LeRobot's main branch's lerobot-train (0.6.1's parser rejects these flags itself)."""
    import importlib.util
    import os
    import subprocess

    from conftest import TINY_FLAGS

    if importlib.util.find_spec("lerobot.configs.parallelism") is None:
        pytest.skip("this LeRobot has no --ema / --parallelism / --accelerator flags (0.6.1)")
    command = [str(Path(sys.executable).parent / "lerobot-train"), "--dataset.repo_id=local/tiny",
               f"--dataset.root={tiny_dataset}", "--policy.type=fdp", "--policy.push_to_hub=false", *TINY_FLAGS,
               "--policy.priority=prop>vision,env-state", "--steps=2", "--batch_size=2", "--num_workers=0",
               "--wandb.enable=false", f"--output_dir={tmp_path / 'out'}", flag]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode != 0
    assert f"{flag}: FDP" in result.stderr, result.stderr[-3000:]
    assert "Start offline training" not in result.stderr
