"""The simulated FR3 under LeRobot's async inference, as ``benchmarks.performance.async_rate`` measures it
and the async-inference tests drive it: a small FR3-shaped dataset (joints + gripper state, wrist and
static cameras, 10 fps), an FDP checkpoint trained on it with ``lerobot-train``, ``lerobot-fdp-policy-server``
on a free loopback port and ``lerobot-fdp-robot-client --robot.type=fr3 --robot.backend=sim`` as
subprocesses, and the FR3's and the client's summaries parsed from the client's log.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent
JOINTS = [f"joint_{i}.pos" for i in range(1, 8)]  # lerobot_fdp.robots.fr3.fr3.JOINT_KEYS
NAMES = [*JOINTS, "gripper.pos"]
HOME = np.array([0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854])  # FR3Config.home_joints
MODELS = {
    "tiny": ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.lowdim_hidden_dim=32",
             "--policy.lowdim_embed_dim=16"],
    "dit-s": [],  # FDPConfig's defaults
}
GUARD = re.compile(r"safety guard summary: (\d+) commands accepted, episode_failed=(\w+)")
SENT = re.compile(r"commands sent to the sim backend: (\d+)")
SUMMARY = re.compile(r"robot client summary: (\d+) actions executed in ([\d.]+) s from the first command "
                     r"\(([\d.]+) actions/s at --fps=(\d+)\), first command (\S+) s after the control loop started, "
                     r"last command at (\S+), fault at (\S+), exit (\d+)")
EXITS = re.compile(r"robot client exits at ([\d.]+), status (\d+)")


def env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "WANDB_MODE": "disabled"}


def write_fr3_dataset(root: Path, episodes: int = 2, frames: int = 24, image_hw: tuple[int, int] = (24, 32)) -> Path:
    """A 10 fps LeRobotDataset shaped as the FR3 records: each action a joint target within 0.01 rad of the
    state (a slow sinusoid about the FR3 home pose), so a policy trained on it commands steps well inside
    the FR3's 0.1 rad joint-delta guard from home."""
    from lerobot.datasets import LeRobotDataset

    h, w = image_hw
    vector = {"dtype": "float32", "shape": (8,), "names": NAMES}
    image = {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    features = {"observation.state": vector, "observation.images.wrist": image, "observation.images.static": image,
                "action": vector}
    dataset = LeRobotDataset.create("local/fr3_async", fps=10, features=features, root=root, robot_type="fr3",
                                    use_videos=False)
    for episode in range(episodes):
        for i in range(frames + 1):
            joints = HOME + 0.01 * np.sin(0.3 * i + episode + np.arange(7))
            target = HOME + 0.01 * np.sin(0.3 * (i + 1) + episode + np.arange(7))
            state = np.append(joints, 0.04).astype(np.float32)
            shade = np.full((h, w, 3), 100 + 10 * (i % 5), dtype=np.uint8)
            dataset.add_frame({"observation.state": state, "observation.images.wrist": shade,
                               "observation.images.static": shade[::-1].copy(),
                               "action": np.append(target, 0.04).astype(np.float32), "task": "push the block"})
        dataset.save_episode()
    dataset.finalize()
    return root


def train(dataset: Path, out: Path, model: str = "tiny", steps: int = 2, timeout: float = 300) -> Path:
    """An FDP ``prop>vision`` checkpoint trained by lerobot-train (``dit-s``: base, then block-wise residual)."""
    common = ["--dataset.repo_id=local/fr3_async", f"--dataset.root={dataset}", "--policy.type=fdp",
              "--policy.device=cpu", "--policy.push_to_hub=false", f"--steps={steps}", "--batch_size=2",
              f"--save_freq={steps}", "--log_freq=1", "--num_workers=0", "--wandb.enable=false"]
    phases = [("base", ["--policy.priority=prop>vision", "--policy.phase=base", *MODELS[model]])]
    if model != "tiny":
        base = out / "base/checkpoints/last/pretrained_model"
        phases.append(("residual", ["--policy.phase=residual", f"--policy.base_path={base}"]))
    for name, flags in phases:
        if (out / name / "checkpoints/last/pretrained_model/config.json").exists():
            continue  # trained by an earlier run in this workdir
        proc = subprocess.run([str(BIN / "lerobot-train"), *common, *flags, f"--output_dir={out / name}"],
                              cwd=out.parent, env=env(), capture_output=True, text=True, timeout=timeout, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"lerobot-train ({name}) failed:\n{(proc.stdout + proc.stderr)[-3000:]}")
    return out / phases[-1][0] / "checkpoints/last/pretrained_model"



def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def policy_server(workdir: Path, fps: int, timeout: float = 60):
    """``lerobot-fdp-policy-server`` on a free loopback port, listening; yields (Popen, port, log path)."""
    port = free_port()
    log = workdir / f"server-{port}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "lerobot_fdp.deploy.policy_server", "--host=127.0.0.1",
                                 f"--port={port}", f"--fps={fps}"], cwd=workdir, env=env(), stdout=out,
                                stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "PolicyServer started on" in log.read_text() or proc.poll() is not None, timeout)
        if proc.poll() is not None:
            raise RuntimeError(f"the policy server exited {proc.returncode}:\n{log.read_text()[-3000:]}")
        yield proc, port, log
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def wait_for(condition, timeout: float, poll: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll)
    return False


def client_command(checkpoint: Path, port: int, fps: int, *extra: str, image_hw=(48, 64), actions_per_chunk=8,
                   module: str = "lerobot_fdp.deploy.robot_client"):
    """The client's command line (``module``: also LeRobot's own ``lerobot.async_inference.robot_client``)."""
    return [sys.executable, "-m", module, "--robot.type=fr3", "--robot.backend=sim",
            "--robot.id=fr3_sim", f"--robot.control_hz={fps}", f"--robot.sim_image_height={image_hw[0]}",
            f"--robot.sim_image_width={image_hw[1]}", f"--server_address=127.0.0.1:{port}", "--policy_type=fdp",
            f"--pretrained_name_or_path={checkpoint}", f"--actions_per_chunk={actions_per_chunk}", f"--fps={fps}",
            "--task=push the block", *extra]


def start_client(command: list[str], workdir: Path, name: str = "client"):
    log = workdir / f"{name}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(command, cwd=workdir, env=env(), stdout=out, stderr=subprocess.STDOUT)
    return proc, log


def parse(log: str) -> dict:
    """The FR3's and the client's summaries: actions the robot executed, the guard's verdict, the rate."""
    guard, sent, summary = GUARD.search(log), SENT.search(log), SUMMARY.search(log)
    if not (guard and sent and summary):
        raise ValueError(f"no summary in the client's log:\n{log[-3000:]}")
    first, last, fault = (None if v == "none" else float(v) for v in summary.group(5, 6, 7))
    exits = EXITS.search(log)
    return {"exits_at": float(exits.group(1)) if exits else None,"accepted": int(guard.group(1)), "episode_failed": guard.group(2) == "True", "sent": int(sent.group(1)),
            "executed": int(summary.group(1)), "span_s": float(summary.group(2)), "rate": float(summary.group(3)),
            "fps": int(summary.group(4)), "first_command_after_s": first, "last_command_at": last,
            "fault_at": fault, "exit": int(summary.group(8))}
