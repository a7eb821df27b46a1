"""lerobot-fdp-inspect on a real checkpoint in a real env: the project's recorder -> lerobot-train base
and residual (tiny) -> lerobot-fdp-inspect in MuJoCo, writing the trace and the picture."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY_FLAGS

pytestmark = pytest.mark.slow  # LeRobot's CLIs as subprocesses

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
ENV_FLAGS = ["--env.type=fdp_metaworld", "--env.task=reach-v3", "--env.cameras=corner2", "--env.image_size=32"]
CAMERA = "observation.images.corner2"


def run(args):
    result = subprocess.run([str(a) for a in args], capture_output=True, text=True, env=ENV, timeout=300)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    return result.stdout + result.stderr


@pytest.fixture(scope="module")
def residual(tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    data = root / "reach"
    run([BIN / "lerobot-fdp-record", "--env", "metaworld", "--task", "reach-v3", "--episodes", "2",
         "--cameras", "corner2", "--image-size", "32", "--output", data])
    common = ["--dataset.repo_id=local/reach", f"--dataset.root={data}", "--policy.type=fdp",
              "--policy.push_to_hub=false", *TINY_FLAGS, "--policy.priority=prop,env-state>vision", "--steps=6",
              "--batch_size=8", "--save_freq=6", "--log_freq=3", "--num_workers=0", "--wandb.enable=false"]
    run([BIN / "lerobot-train", *common, f"--output_dir={root / 'base'}"])
    run([BIN / "lerobot-train", *common, "--policy.phase=residual",
         f"--policy.base_path={root / 'base' / 'checkpoints' / 'last'}", f"--output_dir={root / 'fdp'}"])
    return root / "fdp" / "checkpoints" / "last" / "pretrained_model"


def inspect(checkpoint, out, *flags):
    log = run([BIN / "lerobot-fdp-inspect", f"--policy.path={checkpoint}", *ENV_FLAGS, "--episodes=2",
               "--max_steps=20", f"--output_dir={out}", *flags])
    return json.loads((out / "trace.json").read_text()), log


def test_inspect_traces_each_chunk_and_draws_the_picture(residual, tmp_path):
    trace, log = inspect(residual, tmp_path / "composed")
    assert len(trace["episodes"]) == 2 and len(trace["episodes"][1]) >= 8  # the second episode is a new one
    steps = trace["episodes"][0]
    assert trace["priority"] == "prop,env-state>vision" and 1 <= len(steps) <= 20
    assert [s["chunk"] for s in steps] == [i // 8 for i in range(len(steps))]  # a chunk every n_action_steps
    assert all(s["eps_base"] > 0 and s["eps_residual"] >= 0 and set(s["ablation"]) == {CAMERA} for s in steps)
    assert (tmp_path / "composed" / "influence.png").stat().st_size > 10_000
    assert "mean ||eps_theta||=" in log


def test_with_the_residual_off_nothing_leans_on_the_camera(residual, tmp_path):
    """--policy.residual_scale=0: the base alone, which never reads the camera: the residual's share
    and the camera ablation are exactly zero."""
    trace, _ = inspect(residual, tmp_path / "base_alone", "--policy.residual_scale=0")
    steps = trace["episodes"][0]
    assert all(s["eps_residual"] == 0.0 and s["ablation"][CAMERA] == 0.0 for s in steps)


def test_a_non_fdp_checkpoint_is_refused_naming_it(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"type": "diffusion"}))
    result = subprocess.run([str(BIN / "lerobot-fdp-inspect"), f"--policy.path={tmp_path}", *ENV_FLAGS],
                            capture_output=True, text=True, env=ENV, timeout=120)
    assert result.returncode != 0 and "is a 'diffusion' policy; lerobot-fdp-inspect reads FDP" in result.stderr
