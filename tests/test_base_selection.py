"""A checkpoint's held-out loss is the one measured at its own step; validating more finely than saving
keeps the whole curve; a schedule whose checkpoints cannot carry their own step's loss is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY_FLAGS, random_batch, tiny_config

from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.validation import VALIDATION_FILE, best_checkpoint, check_validation_schedule

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def train_steps(policy: FDPPolicy, n: int) -> None:
    """``n`` training steps (a forward each; the weights moved as an optimizer would)."""
    for step in range(n):
        batch = random_batch(batch_size=4, seed=step)
        batch["index"] = torch.arange(4)
        policy.forward(batch)
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.01 * torch.randn_like(p))


def validate(policy: FDPPolicy, seed: int) -> None:
    """One of lerobot-train's evaluation rounds: eval mode, held-out batches, back to train mode."""
    policy.eval()
    held_out = random_batch(batch_size=4, seed=seed)
    held_out["index"] = torch.arange(100, 104)
    policy.forward(held_out)
    policy.train()


def test_a_checkpoint_records_the_loss_of_its_own_step(tmp_path):
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state")).train()
    train_steps(policy, 2)
    validate(policy, seed=10)  # step 2
    train_steps(policy, 2)
    validate(policy, seed=10)  # step 4
    at_2, at_4 = policy.lifecycle.validation.history[2], policy.lifecycle.validation.history[4]
    assert at_2 != at_4
    policy.save_pretrained(tmp_path / "000004")
    saved = json.loads((tmp_path / "000004" / VALIDATION_FILE).read_text())
    assert saved == {"validation_loss": at_4, "step": 4, "history": {"2": at_2, "4": at_4}}
    train_steps(policy, 1)
    policy.save_pretrained(tmp_path / "000005")  # no round at step 5: no loss of its own, the curve kept
    saved = json.loads((tmp_path / "000005" / VALIDATION_FILE).read_text())
    assert saved["validation_loss"] is None and saved["step"] == 5 and saved["history"] == {"2": at_2, "4": at_4}


def test_selection_reads_only_losses_measured_at_the_checkpoints_step(tmp_path, capsys):
    records = {"000004": {"validation_loss": 0.5, "step": 4}, "000006": {"validation_loss": None, "step": 6},
               "000008": {"validation_loss": 0.4, "step": 8}, "000009": {"validation_loss": None, "step": 9}}
    for step, record in records.items():
        folder = tmp_path / "checkpoints" / step / "pretrained_model"
        folder.mkdir(parents=True)
        (folder / VALIDATION_FILE).write_text(json.dumps(record))
    assert best_checkpoint(str(tmp_path)).parent.name == "000008"
    assert "not validated at their step, so not candidates: 000006, 000009" in capsys.readouterr().out
    for step in ("000004", "000008"):
        (tmp_path / "checkpoints" / step / "pretrained_model" / VALIDATION_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="records a validation.json loss at its own step"):
        best_checkpoint(str(tmp_path))


def test_a_schedule_whose_checkpoints_miss_their_own_step_is_refused():
    check_validation_schedule(2, 4)  # validates twice per checkpoint: fine
    check_validation_schedule(None, None)
    check_validation_schedule(0, 3)  # no validation
    with pytest.raises(ValueError, match=r"--save_freq=4 is not a multiple of --eval_steps=3"):
        check_validation_schedule(3, 4)


def lerobot_train(dataset, out, *flags):
    command = [str(BIN / "lerobot-train"), "--dataset.repo_id=local/tiny", f"--dataset.root={dataset}",
               "--policy.type=fdp", "--policy.push_to_hub=false", *TINY_FLAGS, "--batch_size=8", "--num_workers=0",
               "--wandb.enable=false", "--log_freq=100", "--policy.priority=prop>vision,env-state",
               "--dataset.eval_split=0.25", f"--output_dir={out}", *flags]
    return subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)


@pytest.mark.slow  # LeRobot's CLI
def test_lerobot_train_validates_more_finely_than_it_saves(tiny_dataset, tmp_path):
    out = tmp_path / "fine"
    result = lerobot_train(tiny_dataset, out, "--steps=8", "--eval_steps=2", "--save_freq=4")
    assert result.returncode == 0, result.stderr[-3000:]
    logged = {int(s): float(v) for s, v in
              (line.split("step ")[1].split(": eval_loss=") for line in result.stderr.splitlines()
               if ": eval_loss=" in line)}
    assert sorted(logged) == [2, 4, 6, 8]
    for step in (4, 8):
        saved = json.loads((out / "checkpoints" / f"{step:06d}" / "pretrained_model" / VALIDATION_FILE).read_text())
        assert saved["step"] == step and round(saved["validation_loss"], 4) == logged[step]
        assert [int(s) for s in saved["history"]] == [s for s in (2, 4, 6, 8) if s <= step]


@pytest.mark.slow  # LeRobot's CLI
def test_lerobot_train_refuses_a_schedule_with_unvalidated_checkpoints_before_training(tiny_dataset, tmp_path):
    out = tmp_path / "coarse"
    result = lerobot_train(tiny_dataset, out, "--steps=8", "--eval_steps=3", "--save_freq=4")
    assert result.returncode != 0
    assert "--save_freq=4 is not a multiple of --eval_steps=3" in result.stderr
    assert not (out / "checkpoints").exists()


def test_a_run_folder_as_base_path_takes_its_last_checkpoint_and_logs_it(tmp_path, caplog):
    """``--policy.base_path=outputs/arm_base`` (a run folder, as docs/training.md writes it) with the default
    ``base_selection=last``: the checkpoint ``checkpoints/last`` links to, named in the log."""
    from safetensors.torch import load_file

    from lerobot_fdp.policy.base_checkpoint import BaseCheckpoint

    run = tmp_path / "arm_base"
    for seed, step in enumerate(("000002", "000004")):
        torch.manual_seed(seed)
        FDPPolicy(tiny_config(priority="prop>vision,env-state")).save_pretrained(
            run / "checkpoints" / step / "pretrained_model")
    (run / "checkpoints" / "last").symlink_to("000004")  # as lerobot-train links it
    chosen = run / "checkpoints" / "000004" / "pretrained_model"
    with caplog.at_level("INFO"):
        assert BaseCheckpoint.resolve(str(run)).source == str(chosen)
        policy = FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(run)))
    assert f"taking its last checkpoint, {chosen}" in caplog.text
    assert policy.base_source == str(chosen)
    saved = {k.removeprefix("base."): v for k, v in load_file(chosen / "model.safetensors").items()
             if k.startswith("base.")}
    assert saved and all(torch.equal(v, policy.model.base.state_dict()[k]) for k, v in saved.items())
    # A folder that is neither a checkpoint nor a run still says where it looked.
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"holds no config.json .*checkpoints/last/pretrained_model"):
        BaseCheckpoint.resolve(str(tmp_path / "empty"))
