"""Executed-action rate of FDP served by LeRobot's async inference on the simulated FR3.

Writes a small FR3-shaped dataset (joints + gripper state, wrist and static cameras, 10 fps), trains an FDP
checkpoint on it with ``lerobot-train`` (``tiny``: the tests' model, base phase; ``dit-s``: the defaults,
DiT-S 12 x 384, base then block-wise residual, ``prop>vision``; a few steps: the rate does not depend on
the weights), then per ``--fps``: starts ``lerobot-fdp-policy-server`` on a free loopback port, runs
``lerobot-fdp-robot-client --robot.type=fr3 --robot.backend=sim`` for ``--seconds`` and stops it with
SIGINT, and reads the actions the FR3 executed from its guard summary. ``--set key=value`` overrides the
checkpoint's config.json in a copy (e.g. ``--set sampler=dpm_solver --set num_inference_steps=4``).
The dataset, the training, the server and the client: ``benchmarks.harness.fr3_async``.

    .venv/bin/python -m benchmarks.performance.async_rate --model dit-s --fps 10 30 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import time
from pathlib import Path

import numpy as np

from benchmarks.harness.fr3_async import (
    MODELS,
    client_command,
    parse,
    policy_server,
    start_client,
    train,
    wait_for,
    write_fr3_dataset,
)

REPO = Path(__file__).resolve().parents[2]
CHUNK_MS = re.compile(r"Observation \d+ \| Total time: ([\d.]+)ms")  # LeRobot's server, per chunk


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
