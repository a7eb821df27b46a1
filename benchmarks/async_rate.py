"""Executed-action rate of FDP served by LeRobot's async inference on the simulated FR3.

Writes a small FR3-shaped dataset (joints + gripper state, wrist and static cameras, 10 fps), trains an FDP
checkpoint on it with ``lerobot-train`` (``tiny``: the tests' model, base phase; ``dit-s``: the defaults,
DiT-S 12 x 384, base then block-wise residual, ``prop>vision``; a few steps: the rate does not depend on
the weights), then per ``--fps``: starts ``lerobot-fdp-policy-server`` on a free loopback port, runs
``lerobot-fdp-robot-client --robot.type=fr3 --robot.backend=sim`` for ``--seconds`` and stops it with
SIGINT, and reads the actions the FR3 executed from its guard summary. ``--set key=value`` overrides the
checkpoint's config.json in a copy (e.g. ``--set sampler=dpm_solver --set num_inference_steps=4``).

    .venv/bin/python -m benchmarks.async_rate --model dit-s --fps 10 30 --seconds 20
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
JOINTS = [f"joint_{i}.pos" for i in range(1, 8)]  # lerobot_fdp.robots.fr3.fr3.JOINT_KEYS
NAMES = [*JOINTS, "gripper.pos"]
HOME = np.array([0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854])  # FR3Config.home_joints
MODELS = {
    "tiny": ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.lowdim_hidden_dim=32",
             "--policy.lowdim_embed_dim=16"],
    "dit-s": [],  # FDPConfig's defaults
}
CHUNK_MS = re.compile(r"Observation \d+ \| Total time: ([\d.]+)ms")  # LeRobot's server, per chunk
GUARD = re.compile(r"safety guard summary: (\d+) commands accepted, episode_failed=(\w+)")
SENT = re.compile(r"commands sent to the sim backend: (\d+)")
SUMMARY = re.compile(r"robot client summary: (\d+) actions executed in ([\d.]+) s from the first command "
                     r"\(([\d.]+) actions/s at --fps=(\d+)\), first command (\S+) s after the control loop started, "
                     r"last command at (\S+), fault at (\S+), exit (\d+)")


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


def with_overrides(checkpoint: Path, overrides: dict[str, object], dst: Path) -> Path:
    """A copy of ``checkpoint`` whose config.json has ``overrides`` (the checkpoint itself if none)."""
    if not overrides:
        return checkpoint
    shutil.copytree(checkpoint, dst)
    config = json.loads((dst / "config.json").read_text())
    unknown = sorted(set(overrides) - set(config))
    if unknown:
        raise ValueError(f"--set: {unknown} are not fields of {checkpoint}/config.json")
    config.update(overrides)
    (dst / "config.json").write_text(json.dumps(config, indent=4))
    return dst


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
    return {"accepted": int(guard.group(1)), "episode_failed": guard.group(2) == "True", "sent": int(sent.group(1)),
            "executed": int(summary.group(1)), "span_s": float(summary.group(2)), "rate": float(summary.group(3)),
            "fps": int(summary.group(4)), "first_command_after_s": first, "last_command_at": last,
            "fault_at": fault, "exit": int(summary.group(8))}


def run_for(checkpoint: Path, workdir: Path, fps: int, seconds: float, *client_flags: str, **client_kwargs) -> dict:
    """Server and client for ``seconds`` of control, then SIGINT: the parsed summary."""
    with policy_server(workdir, fps) as (_, port, server_log):
        command = client_command(checkpoint, port, fps, *client_flags, **client_kwargs)
        proc, log = start_client(command, workdir, f"client-{fps}")
        wait_for(lambda: "Control loop thread starting" in log.read_text() or proc.poll() is not None, 120)
        time.sleep(seconds)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        chunk_ms = [float(ms) for ms in CHUNK_MS.findall(server_log.read_text())]
        return {**parse(log.read_text()), "chunks": len(chunk_ms),
                "chunk_ms": float(np.median(chunk_ms[1:] or chunk_ms)) if chunk_ms else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=sorted(MODELS), default="dit-s")
    parser.add_argument("--fps", type=int, nargs="+", default=[10, 30])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field of the checkpoint's config.json (JSON value), repeatable")
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs/async_rate")
    parser.add_argument("--checkpoint", type=Path, help="reuse this FDP checkpoint instead of training one")
    parser.add_argument("--server-timeout-s", type=float, default=60.0,
                        help="the client's --server_timeout_s: long, so a slow server lowers the rate instead of "
                             "ending the run (the default 2 s ends it once a chunk takes longer)")
    args = parser.parse_args()
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set expects KEY=VALUE, got {item!r}")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    args.workdir.mkdir(parents=True, exist_ok=True)
    checkpoint = args.checkpoint
    if checkpoint is None:
        data = args.workdir / f"data-{args.model}"
        if not data.exists():
            write_fr3_dataset(data, image_hw=(96, 128) if args.model == "dit-s" else (24, 32))
        checkpoint = train(data, args.workdir / f"train-{args.model}", args.model)
    served = with_overrides(checkpoint, overrides, args.workdir / f"served-{time.time_ns()}")
    image_hw = (96, 128) if args.model == "dit-s" else (48, 64)
    print(f"checkpoint {checkpoint}, overrides {overrides or 'none'}, {args.seconds:g} s per run, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("| --fps | first command after s | actions executed | in s | executed actions/s | / fps | chunks | "
          "server ms/chunk (median, after the first) | guard: accepted, failed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for fps in args.fps:
        r = run_for(served, args.workdir, fps, args.seconds, f"--server_timeout_s={args.server_timeout_s}",
                    image_hw=image_hw)
        first = "none" if r["first_command_after_s"] is None else f"{r['first_command_after_s']:.1f}"
        chunk_ms = "none" if r["chunk_ms"] is None else f"{r['chunk_ms']:.0f}"
        print(f"| {fps} | {first} | {r['executed']} | {r['span_s']:.1f} | {r['rate']:.2f} | {r['rate'] / fps:.2f} | "
              f"{r['chunks']} | {chunk_ms} | {r['accepted']}, {r['episode_failed']} |", flush=True)


if __name__ == "__main__":
    main()
