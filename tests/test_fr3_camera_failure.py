"""A camera that stops delivering frames on --robot.type=fr3: the robot passes black frames on, FDP
(`prop>vision`) acts on its base alone, the joint-delta guard checks every command, nothing crashes.

Through LeRobot's own CLIs (subprocesses): a scripted two-goal reach recorded from the MuJoCo FR3 with
two cameras -> lerobot-train base then residual (tiny) -> lerobot-rollout with
--robot.sim_camera_failure_step (the sim cameras deliver nothing from that observation on)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.harness.fr3_reach import record

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
TINY = ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.lowdim_hidden_dim=32",
        "--policy.lowdim_embed_dim=16", "--policy.device=cpu", "--policy.push_to_hub=false"]
ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def run(args, timeout=300):
    proc = subprocess.run([str(a) for a in args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stdout + proc.stderr


def train(data, out, *flags):
    rc, log = run([BIN / "lerobot-train", "--dataset.repo_id=local/fr3_two_goal_reach", f"--dataset.root={data}",
                   "--policy.type=fdp", "--policy.priority=prop>vision", *TINY, *flags, "--steps=4", "--batch_size=4",
                   "--save_freq=4", "--log_freq=2", "--num_workers=0", "--wandb.enable=false", f"--output_dir={out}"])
    assert rc == 0, log[-3000:]
    return out / "checkpoints/last/pretrained_model"


def test_a_dead_camera_makes_fdp_act_on_its_base_while_the_guard_checks_every_command(tmp_path):
    data = tmp_path / "data"
    record(data, episodes=2, steps=12, seed=0, cameras=("wrist", "static"))
    base = train(data, tmp_path / "base", "--policy.phase=base")
    residual = train(data, tmp_path / "residual", "--policy.phase=residual", f"--policy.base_path={base}")

    rc, log = run([BIN / "lerobot-rollout", "--strategy.type=base", f"--policy.path={residual}", "--robot.type=fr3",
                   "--robot.backend=sim", "--robot.id=fr3_sim", "--robot.sim_image_height=48",
                   "--robot.sim_image_width=64", "--robot.control_hz=10", "--robot.safety_threshold=1.0",
                   "--robot.sim_camera_failure_step=5", "--fps=10", "--duration=3", "--task=reach",
                   "--return_to_initial_position=false", "--play_sounds=false"])
    assert rc == 0, log[-3000:]
    assert "Duration limit reached" in log
    assert len(re.findall(r"CAMERA FAILURE: '(wrist|static)' delivered no frame \(RuntimeError", log)) == 2  # once each
    fallbacks = re.findall(r"FDP: de-prioritised input '(observation\.images\.\w+)' failed \(constant\)[^:]*: "
                           r"acting on the base alone", log)
    assert fallbacks, log[-3000:]
    accepted, failed = re.search(r"safety guard summary: (\d+) commands accepted, episode_failed=(\w+)", log).groups()
    sent = re.search(r"commands sent to the sim backend: (\d+)", log).group(1)
    assert int(accepted) == int(sent) > 10 and failed == "False"  # every command passed the guard, and was sent
