"""End to end on the simulated FR3, through LeRobot 0.6.1's own entry points (each run as a subprocess):

lerobot-record (fr3 sim + fr3_spacemouse teleop, 30 Hz) -> downsample 30 -> 10 Hz -> lerobot-train (fdp,
prop>vision, tiny) -> lerobot-rollout (fr3 sim, trained checkpoint), once completing within the safety
threshold and once with a threshold every command exceeds, to show the guard sits in the rollout's path.

The SpaceMouse is replaced at the pyspacemouse import boundary by a scripted module placed first on
PYTHONPATH. The commands match docs/real_robot.md (sim variants).
"""

import glob
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lerobot_fdp.robots.fr3.fr3 import JOINT_KEYS

pytestmark = pytest.mark.slow  # every test here runs LeRobot's CLIs as subprocesses

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
TINY = ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.lowdim_hidden_dim=32",
        "--policy.lowdim_embed_dim=16", "--policy.device=cpu", "--policy.push_to_hub=false"]
SIM_ROBOT = ["--robot.type=fr3", "--robot.backend=sim", "--robot.id=fr3_sim", "--robot.sim_image_height=48",
             "--robot.sim_image_width=64"]
# Until lerobot_fdp/__init__.py imports lerobot_fdp.teleoperators, load it explicitly (harmless after).
TELEOP_PLUGIN = "--teleop.discover_packages_path=lerobot_fdp.teleoperators"

FAKE_PYSPACEMOUSE = textwrap.dedent('''
    """Scripted stand-in for pyspacemouse: +x, back, +z, back (15 reads each at half deflection);
    button 0 (close) on reads 30-34, button 1 (open) on reads 55-59 of every 60."""
    import types
    AxisConvention = types.SimpleNamespace(ROS="ros")

    class _Device:
        n = 0
        def read(self):
            phase, i = divmod(self.n % 60, 15)
            self.n += 1
            s = 0.5 if phase in (0, 2) else -0.5
            buttons = [1, 0] if 30 <= self.n % 60 < 35 else [0, 1] if self.n % 60 >= 55 else [0, 0]
            return types.SimpleNamespace(x=s if phase < 2 else 0.0, y=0.0, z=s if phase >= 2 else 0.0,
                                         roll=0.0, pitch=0.0, yaw=0.0, buttons=buttons)
        def close(self):
            print("fake spacemouse closed")

    def open(**kwargs):
        print("fake spacemouse opened", kwargs)
        return _Device()
''')


def run(args, env, timeout=120):
    proc = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stdout + proc.stderr


def frames(root):
    return pd.concat([pd.read_parquet(f) for f in sorted(glob.glob(f"{root}/data/*/*.parquet"))])


def guard_summary(log):
    m = re.search(r"safety guard summary: (\d+) commands accepted, episode_failed=(\w+)", log)
    assert m, log[-3000:]
    return int(m.group(1)), m.group(2) == "True"


def test_record_downsample_train_rollout(tmp_path):
    fake = tmp_path / "fake_device"
    fake.mkdir()
    (fake / "pyspacemouse.py").write_text(FAKE_PYSPACEMOUSE)
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1",
           "PYTHONPATH": os.pathsep.join([str(fake), os.environ.get("PYTHONPATH", "")])}
    d30, d10, out = tmp_path / "fr3_sim_30hz", tmp_path / "fr3_sim_10hz", tmp_path / "train"

    # 1. Record 2 episodes x 3 s at 30 Hz with the (fake) SpaceMouse (180 frames; >= 60 even at a third of
    #    the rate, as on a loaded machine).
    rc, log = run([BIN / "lerobot-record", *SIM_ROBOT, "--robot.control_hz=30", "--teleop.type=fr3_spacemouse",
                   TELEOP_PLUGIN, "--teleop.max_linear_speed=0.05", "--dataset.repo_id=local/fr3_sim_30hz",
                   f"--dataset.root={d30}", "--dataset.fps=30", "--dataset.single_task=push the block",
                   "--dataset.num_episodes=2", "--dataset.episode_time_s=3", "--dataset.reset_time_s=0",
                   "--dataset.video=false", "--dataset.push_to_hub=false", "--play_sounds=false"], env)
    assert rc == 0, log[-3000:]
    assert "fake spacemouse opened" in log and "fake spacemouse closed" in log
    info = json.loads((d30 / "meta/info.json").read_text())
    assert info["fps"] == 30 and info["robot_type"] == "fr3" and info["total_episodes"] == 2
    assert info["features"]["action"]["names"] == [*JOINT_KEYS, "gripper.pos"]
    assert {"observation.images.wrist", "observation.images.static"} <= set(info["features"])
    rec = frames(d30)
    accepted, failed = guard_summary(log)
    assert accepted == len(rec) >= 60 and not failed  # every recorded joint target passed the guard
    action = np.stack(rec["action"].to_numpy())
    state = np.stack(rec["observation.state"].to_numpy())
    assert set(np.round(action[:, 7].astype(float), 3)) == {0.0, 0.08}  # buttons closed and reopened the gripper
    assert np.linalg.norm(action[:, :7] - state[:, :7], axis=1).max() < 0.05  # targets track the arm
    joint_range = np.linalg.norm(action[:, :7].max(0) - action[:, :7].min(0))
    assert 0.02 < joint_range < 0.1  # the arm moved; any two recorded targets are < threshold apart

    # 2. 30 Hz -> 10 Hz.
    rc, log = run([sys.executable, "-m", "lerobot_fdp.robots.fr3.downsample", "--src", d30, "--dst", d10,
                   "--factor", "3", "--repo-id", "local/fr3_sim_10hz"], env)
    assert rc == 0, log[-3000:]
    assert json.loads((d10 / "meta/info.json").read_text())["fps"] == 10
    sizes = rec.groupby("episode_index").size()
    assert len(frames(d10)) == sum((n + 2) // 3 for n in sizes)

    # 3. Train prop>vision FDP (tiny, 4 steps).
    rc, log = run([BIN / "lerobot-train", "--dataset.repo_id=local/fr3_sim_10hz", f"--dataset.root={d10}",
                   "--policy.type=fdp", "--policy.priority=prop>vision", "--policy.phase=base", *TINY,
                   "--steps=4", "--batch_size=4", "--save_freq=4", "--log_freq=2", "--num_workers=0",
                   "--wandb.enable=false", f"--output_dir={out}"], env)
    assert rc == 0, log[-3000:]
    ckpt = out / "checkpoints/last/pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "fdp" and config["priority"] == "prop>vision"

    rollout = [BIN / "lerobot-rollout", "--strategy.type=base", f"--policy.path={ckpt}", *SIM_ROBOT,
               "--robot.control_hz=10", "--fps=10", "--duration=2", "--task=push the block",
               "--return_to_initial_position=false", "--play_sounds=false"]
    # 4a. Roll out: every policy command passes the guard (threshold 0.1 rad), the rollout completes.
    rc, log = run(rollout, env)
    assert rc == 0, log[-3000:]
    accepted, failed = guard_summary(log)
    assert accepted > 0 and not failed and "SAFETY STOP" not in log
    assert "Duration limit reached" in log

    # 4b. Same rollout, threshold no command can meet: the first command halts it, nothing is sent.
    rc, log = run([*rollout, "--robot.safety_threshold=1e-6"], env)
    assert rc != 0 and "SafetyStopError" in log
    assert "SAFETY STOP: nothing sent, robot stopped, episode marked failed" in log
    assert guard_summary(log) == (0, True)
    assert "Duration limit reached" not in log
