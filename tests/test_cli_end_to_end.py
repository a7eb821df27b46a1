"""End to end through LeRobot's unchanged ``lerobot-train``: base phase, residual phase, reload, push."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY_FLAGS, write_dataset

from lerobot_fdp.policy.base_checkpoint import load_normalizer_stats
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

pytestmark = pytest.mark.slow  # every test here runs LeRobot's CLIs as subprocesses

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def train(dataset, output_dir, *flags, runner=None):
    command = [
        *(runner or [str(BIN / "lerobot-train")]),
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        "--policy.type=fdp",
        "--policy.push_to_hub=false",
        *TINY_FLAGS,
        "--steps=12",
        "--batch_size=8",
        "--save_freq=12",
        "--log_freq=4",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *flags,
    ]
    return subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)


@pytest.fixture(scope="module")
def base_run(tiny_dataset, tmp_path_factory):
    """A base run validated on a held-out episode before each of its three checkpoints."""
    out = tmp_path_factory.mktemp("runs") / "base"
    result = train(
        tiny_dataset,
        out,
        "--policy.priority=prop>vision,env-state",
        "--policy.phase=base",
        "--dataset.eval_split=0.25",
        "--eval_steps=4",
        "--save_freq=4",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result.stderr


@pytest.fixture(scope="module")
def base_checkpoint(base_run):
    return base_run[0] / "checkpoints" / "last" / "pretrained_model"


def test_residual_phase_picks_the_base_checkpoint_with_the_lowest_validation_loss(base_run, tiny_dataset, tmp_path):
    run_dir, log = base_run
    logged = {int(step): float(loss) for step, loss in re.findall(r"step (\d+): eval_loss=([0-9.]+)", log)}
    assert sorted(logged) == [4, 8, 12]
    for step, loss in logged.items():
        saved = json.loads((run_dir / "checkpoints" / f"{step:06d}" / "pretrained_model" / "validation.json").read_text())
        assert round(saved["validation_loss"], 4) == loss
    result = train(
        tiny_dataset,
        tmp_path / "fdp",
        "--policy.priority=prop>vision,env-state",
        "--policy.phase=residual",
        f"--policy.base_path={run_dir}",
        "--policy.base_selection=validation",
        "--steps=2",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    best = min(logged, key=logged.get)
    assert f"step {best:06d} has the lowest validation loss" in result.stdout + result.stderr
    config = json.loads((tmp_path / "fdp" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["base_source"].endswith(f"{best:06d}/pretrained_model")


def test_base_then_residual_through_lerobot_train(base_checkpoint, tmp_path):
    # The residual is trained on another dataset (a shifted camera): few-shot adaptation style.
    shifted = write_dataset(tmp_path / "shifted", episodes=2, image_offset=0.3, seed=1)
    out = tmp_path / "fdp"
    result = train(
        shifted,
        out,
        "--policy.priority=prop>vision,env-state",
        "--policy.phase=residual",
        f"--policy.base_path={base_checkpoint.parent}",  # checkpoints/last works too
        "--policy.zero_layer=linear",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["phase"] == "residual" and config["base_path"] is None
    assert config["n_layers"] == 2  # adopted from the base without repeating the flag

    policy = FDPPolicy.from_pretrained(checkpoint)
    base = FDPPolicy.from_pretrained(base_checkpoint)
    for key, value in base.model.base.state_dict().items():
        assert torch.equal(policy.model.base.state_dict()[key], value), key
    # The frozen base sees the base's normalisation, not the shifted dataset's.
    fdp_stats, base_stats = load_normalizer_stats(str(checkpoint)), load_normalizer_stats(str(base_checkpoint))
    for key in ("observation.state", "action"):
        assert torch.equal(torch.as_tensor(fdp_stats[key]["max"]), torch.as_tensor(base_stats[key]["max"]))
    assert not torch.equal(  # a residual-only modality keeps the new dataset's statistics
        torch.as_tensor(fdp_stats["observation.environment_state"]["mean"]),
        torch.as_tensor(base_stats["observation.environment_state"]["mean"]),
    )
    frame = {
        "observation.state": torch.zeros(1, 5),
        "observation.environment_state": torch.zeros(1, 4),
        "observation.images.top": torch.full((1, 3, 32, 32), 0.5),
    }
    assert policy.select_action(frame).shape == (1, 3)


def test_bad_priority_fails_before_training_and_writes_nothing(tiny_dataset, tmp_path):
    out = tmp_path / "bad"
    result = train(tiny_dataset, out, "--policy.priority=prop>sound")
    assert result.returncode != 0
    assert "unknown modality 'sound'" in result.stderr
    assert "--policy.priority='prop>sound'" in result.stderr  # names the flag; fails before the dataset opens
    assert "Start offline training" not in result.stderr
    assert not out.exists()


def test_push_to_hub_uploads_a_self_contained_folder_and_card(base_checkpoint, tiny_dataset, tmp_path):
    record = tmp_path / "hub.json"
    result = train(
        tiny_dataset,
        tmp_path / "pushed",
        "--policy.priority=prop>vision,env-state",
        "--policy.phase=residual",
        f"--policy.base_path={base_checkpoint}",
        "--policy.push_to_hub=true",
        "--policy.repo_id=someone/fdp-tiny",
        runner=[sys.executable, str(Path(__file__).parent / "offline_hub.py"), str(record), "lerobot-train"],
    )
    assert result.returncode == 0, result.stderr[-3000:]
    uploads = [call for call in json.loads(record.read_text()) if call["call"] == "upload_folder"]
    assert {call["repo_id"] for call in uploads} == {"someone/fdp-tiny"}
    files = {name for call in uploads for name in call["files"]}
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "README.md",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= files
    assert any(name.endswith("normalizer_processor.safetensors") for name in files)
    card = next(call["card"] for call in uploads if call["card"])
    assert "`prop>vision,env-state`" in card
    assert "`observation.state`" in card and "block-wise" in card
    assert "lerobot-eval --policy.path=someone/fdp-tiny" in card


def test_record_train_and_evaluate_with_lerobot_eval(tmp_path):
    """The project's recorder writes demos, lerobot-train fits them, lerobot-eval rolls out in MuJoCo."""
    data = tmp_path / "reach"
    record = subprocess.run(
        [str(BIN / "lerobot-fdp-record"), "--env", "metaworld", "--task", "reach-v3", "--episodes", "2"]
        + ["--cameras", "corner2", "--image-size", "32", "--output", str(data)],
        capture_output=True, text=True, env=ENV, timeout=300,
    )
    assert record.returncode == 0, record.stderr[-3000:]
    assert "Expert success rate" in record.stdout + record.stderr
    result = train(data, tmp_path / "base", "--policy.priority=prop>vision", "--dataset.repo_id=local/reach")
    assert result.returncode == 0, result.stderr[-3000:]
    evaluation = subprocess.run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={tmp_path / 'base' / 'checkpoints' / 'last' / 'pretrained_model'}",
            "--policy.device=cpu",
            "--env.type=fdp_metaworld",
            "--env.task=reach-v3",
            "--env.cameras=corner2",
            "--env.image_size=32",
            "--env.episode_length=24",
            "--env.shift=occlusion",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        capture_output=True, text=True, env=ENV, timeout=300,
    )
    assert evaluation.returncode == 0, evaluation.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and 0.0 <= info["overall"]["pc_success"] <= 100.0


def test_a_residual_trained_on_a_uniform_scene_acts_on_it_in_lerobot_eval(base_checkpoint, tiny_dataset, tmp_path):
    """The tiny dataset's camera shows one colour per frame (its brightness follows the state): the
    residual trained on it acts on such frames in lerobot-eval, and a black camera, never trained
    on, still makes it act on the base alone."""
    out = tmp_path / "fdp"
    result = train(tiny_dataset, out, "--policy.priority=prop>vision,env-state", "--policy.phase=residual",
                   f"--policy.base_path={base_checkpoint}")
    assert result.returncode == 0, result.stderr[-3000:]
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), ENV.get("PYTHONPATH", "")])}

    def evaluate(*flags):
        return subprocess.run(
            [str(BIN / "lerobot-eval"), f"--policy.path={out / 'checkpoints' / 'last' / 'pretrained_model'}",
             "--policy.device=cpu", "--env.discover_packages_path=uniform_scene_env",
             "--env.type=fdp_test_uniform_scene", "--eval.n_episodes=2", "--eval.batch_size=2", *flags,
             f"--output_dir={tmp_path / ('eval' + '-'.join(flags))}"],
            capture_output=True, text=True, env=env, timeout=300,
        )

    uniform = evaluate()
    assert uniform.returncode == 0, uniform.stderr[-3000:]
    assert "failed (constant)" not in uniform.stderr and "FDP fallback total" not in uniform.stderr
    black = evaluate("--env.black=true")
    assert black.returncode == 0, black.stderr[-3000:]
    totals = re.findall(r"FDP fallback total: (\d+) of (\d+) chunks acted on the base alone "
                        r"\(observation\.images\.top: constant x(\d+)\)", black.stderr)
    assert totals and totals[0][0] == totals[0][1] == totals[0][2] and int(totals[0][0]) >= 2, black.stderr[-2000:]


def test_a_480x640_camera_stuck_on_black_grey_or_white_is_seen_in_lerobot_eval(base_checkpoint, tmp_path):
    """A residual trained on a 480x640 uniform scene (brightness 0.1 .. 0.9, resized to 96x96 by the
    preprocessor) records those constant frames and acts on them in lerobot-eval; a camera stuck on
    black or white (never trained on) makes it act on the base alone, and under
    ``--policy.constant_input_check=any`` so does one stuck on grey."""
    dataset = write_dataset(tmp_path / "data", image_size=(480, 640))
    out = tmp_path / "fdp"
    result = train(dataset, out, "--policy.priority=prop>vision,env-state", "--policy.phase=residual",
                   f"--policy.base_path={base_checkpoint}")
    assert result.returncode == 0, result.stderr[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    record = FDPPolicy.from_pretrained(checkpoint).constant_frames
    low, high = (getattr(record, f"{end}_0") for end in ("low", "high"))  # normalised units
    assert float(record.seen_0) == 1.0 and float((high - low).min()) > 1.0, (low, high)
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), ENV.get("PYTHONPATH", "")])}

    def fallbacks(*flags) -> tuple[int, int]:
        """(chunks acted on the base alone, chunks) of a lerobot-eval run at 480x640."""
        evaluation = subprocess.run(
            [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--policy.device=cpu",
             "--env.discover_packages_path=uniform_scene_env", "--env.type=fdp_test_uniform_scene",
             "--env.height=480", "--env.width=640", "--env.episode_length=8", "--eval.n_episodes=1",
             "--eval.batch_size=1", *flags, f"--output_dir={tmp_path / ('eval' + '-'.join(flags))}"],
            capture_output=True, text=True, env=env, timeout=300,
        )
        assert evaluation.returncode == 0, evaluation.stderr[-3000:]
        totals = re.findall(r"FDP fallback total: (\d+) of (\d+) chunks", evaluation.stderr)
        if not totals:
            assert "failed (constant)" not in evaluation.stderr, evaluation.stderr[-2000:]
            return 0, -1
        return int(totals[0][0]), int(totals[0][1])

    assert fallbacks("--env.stuck=0.5") == (0, -1)  # grey, within what training showed: acted on
    for level in ("0.0", "1.0"):  # black, white: every chunk on the base
        acted, chunks = fallbacks(f"--env.stuck={level}")
        assert acted == chunks >= 1, level
    acted, chunks = fallbacks("--env.stuck=0.5", "--policy.constant_input_check=any")
    assert acted == chunks >= 1
