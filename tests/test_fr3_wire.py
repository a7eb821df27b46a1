"""FR3 ``--robot.backend=real`` (franky-control 2.0.0, libfranka 0.21.2) over libfranka's real network protocol.

The robot is franka-sim (PyPI), a server that speaks the Franka protocol (robot server version 10), started on
127.0.0.1 by ``tests/franka_sim_server.py``: in its own venv (created from PyPI when missing), with an arm
model written at run time from gymnasium-robotics' installed Franka assets, recording on the server side
every control command it receives. ``lerobot-rollout`` runs a tiny trained FDP policy against it:

* the joint targets reach the server and the simulated arm follows them; the gripper server (1338) too;
* a planted jump trips the joint-delta guard and the server never receives it;
* faults: the server killed mid-rollout, the command stream interrupted (franka-sim's communication
  constraints), a target the robot itself rejects (a reflex raised by libfranka): each ends the rollout in
  bounded time with an error naming it, the episode failed, nothing more sent, the recorded frames kept;
  franky's error recovery on the next episode.

Everything here needs franky-control in this venv (``pip install -e ".[fr3,test]"``) and PyPI access the first
time (franka-sim's venv, ``~/.cache/lerobot-fdp/franka-sim-venv``, or ``$FRANKA_SIM_VENV``); without them the
tests fail with the reason, they do not skip.
"""

from __future__ import annotations

import glob
import json
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lerobot_fdp.robots.fr3.config_fr3 import FR3_HOME
from lerobot_fdp.robots.fr3.fr3 import GRIPPER_KEY, JOINT_KEYS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from franka_sim_server import (  # noqa: E402
    APPLIED, FINISHED, TIMING_ARTIFACTS, FrankaSimProcess, ensure_server_venv)

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
HOME = np.array(FR3_HOME)
AMPLITUDE = 0.012  # rad: demonstrations wiggle around FR3 home, so any policy output stays well inside 0.1 rad
TINY = ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.lowdim_hidden_dim=32",
        "--policy.lowdim_embed_dim=16", "--policy.device=cpu", "--policy.push_to_hub=false"]
REAL_ROBOT = ["--robot.type=fr3", "--robot.backend=real", "--robot.robot_ip=127.0.0.1", "--robot.id=fr3_loopback",
              "--robot.ignore_realtime=true", "--robot.home_on_connect=true", "--robot.control_hz=10"]

# lerobot-rollout with a test hook around FR3.send_action: logs every command (time, target, outcome) and
# plants what $FR3_WIRE_PLANT asks for, *before* the guard, i.e. as if the policy had produced it.
ROLLOUT_RUNNER = textwrap.dedent('''
    import json, os, sys, time
    import numpy as np
    import torch
    torch.set_num_threads(1)
    from lerobot_fdp.robots.fr3.fr3 import FR3, JOINT_KEYS
    plant = json.loads(os.environ.get("FR3_WIRE_PLANT", "{}"))
    log = open(plant["log"], "a")
    original = FR3.send_action
    calls = [0]

    def send_action(self, action):
        i, action = calls[0], dict(action)
        calls[0] += 1
        planted = None
        if plant.get("jump_at") == i:  # one target far from the measured joints
            planted = "jump"
            q = self.read_joint_positions() + np.asarray(plant["jump"])
            action.update(zip(JOINT_KEYS, map(float, q)))
        if plant.get("walk_at") is not None and i >= plant["walk_at"]:  # walk one joint towards a limit
            planted = "walk"
            q = self.read_joint_positions()
            j = plant["walk_joint"]
            q[j] += float(np.clip(plant["walk_to"] - q[j], -plant["walk_step"], plant["walk_step"]))
            action.update(zip(JOINT_KEYS, map(float, q)))
        entry = {"i": i, "t": time.time(), "target": [float(action[k]) for k in JOINT_KEYS], "planted": planted}
        try:
            out = original(self, action)
        except Exception as e:
            entry["error"] = f"{type(e).__name__}: {e}"
            log.write(json.dumps(entry) + "\\n"); log.flush()
            raise
        log.write(json.dumps(entry) + "\\n"); log.flush()
        return out

    FR3.send_action = send_action
    from lerobot.scripts.lerobot_rollout import main
    main()
''')


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module", autouse=True)
def franky_and_server_venv():
    """franky in this venv and franka-sim's venv: fail (never skip) with the reason when either is missing."""
    try:
        import franky  # noqa: F401
    except ImportError as e:
        pytest.fail(f"the FR3 wire tests need franky-control in this venv: pip install -e \".[fr3]\" ({e})")
    try:
        ensure_server_venv()
    except RuntimeError as e:
        pytest.fail(str(e))


def write_demonstrations(root: Path, episodes: int = 4, frames: int = 40) -> Path:
    """FR3-shaped 10 Hz demonstrations (no camera): joints wiggling around home, action = next state."""
    from lerobot.datasets import LeRobotDataset

    names = [*JOINT_KEYS, GRIPPER_KEY]
    features = {"observation.state": {"dtype": "float32", "shape": (8,), "names": names},
                "action": {"dtype": "float32", "shape": (8,), "names": names}}
    dataset = LeRobotDataset.create("local/fr3_loopback", fps=10, features=features, root=root, robot_type="fr3",
                                    use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi, 8)
        t = np.arange(frames + 1)[:, None]
        states = np.concatenate([HOME, [0.04]]) + AMPLITUDE * np.sin(0.3 * t + phase) * np.r_[np.ones(7), 0.1]
        for i in range(frames):
            dataset.add_frame({"observation.state": states[i].astype(np.float32),
                               "action": states[i + 1].astype(np.float32), "task": "hold still"})
        dataset.save_episode()
    dataset.finalize()
    return root


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """A tiny FDP (``--policy.type=fdp``, base phase on proprioception) trained for a few steps."""
    tmp = tmp_path_factory.mktemp("fr3_wire_policy")
    data = write_demonstrations(tmp / "fr3_loopback")
    out = tmp / "train"
    rc, log = run([BIN / "lerobot-train", "--dataset.repo_id=local/fr3_loopback", f"--dataset.root={data}",
                   "--policy.type=fdp", "--policy.priority=prop", "--policy.phase=base", *TINY, "--steps=20",
                   "--batch_size=8", "--save_freq=20", "--log_freq=10", "--num_workers=0", "--wandb.enable=false",
                   f"--output_dir={out}"], timeout=300)
    assert rc == 0, log[-3000:]
    return out / "checkpoints/last/pretrained_model"


@pytest.fixture
def start_server(tmp_path):
    servers = []

    def start(**kwargs) -> FrankaSimProcess:
        server = FrankaSimProcess(tmp_path / f"server{len(servers)}", **kwargs).start()
        servers.append(server)
        return server

    yield start
    for server in servers:  # by the server's own process id
        server.stop()


def env(tmp_path: Path, **plant) -> dict:
    plant.setdefault("log", str(tmp_path / "commands.jsonl"))
    # One torch thread: policy inference must leave CPU to libfranka's 1 kHz thread (no realtime kernel here).
    return {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "WANDB_MODE": "disabled",
            "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "FR3_WIRE_PLANT": json.dumps(plant)}


def run(args, env=None, timeout=180):
    proc = subprocess.run([str(a) for a in args], cwd=REPO, env=env or {**os.environ, "HF_HUB_OFFLINE": "1"},
                          capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stdout + proc.stderr


def rollout_args(ckpt: Path, *extra: str) -> list:
    return [sys.executable, "-c", ROLLOUT_RUNNER, f"--policy.path={ckpt}", *REAL_ROBOT, "--fps=10",
            "--task=hold still", "--return_to_initial_position=false", "--play_sounds=false", *extra]


def recording_args(root: Path, seconds: float) -> list[str]:
    return ["--strategy.type=episodic", f"--dataset.repo_id=local/rollout_{root.name}", f"--dataset.root={root}",
            "--dataset.single_task=hold still", "--dataset.num_episodes=1", f"--dataset.episode_time_s={seconds}",
            "--dataset.reset_time_s=0", "--dataset.video=false", "--dataset.push_to_hub=false"]


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines()] if Path(path).exists() else []


def guard_summary(log: str) -> tuple[int, bool, int]:
    m = re.search(r"safety guard summary: (\d+) commands accepted, episode_failed=(\w+)", log)
    sent = re.search(r"commands sent to the real backend: (\d+)", log)
    assert m and sent, log[-3000:]
    return int(m.group(1)), m.group(2) == "True", int(sent.group(1))


def recorded_frames(root: Path) -> pd.DataFrame:
    files = sorted(glob.glob(f"{root}/data/*/*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files]) if files else pd.DataFrame()


@pytest.fixture
def start_rollout():
    """Start lerobot-rollout in the background; whatever still runs at the end is killed by its process id."""
    procs = []

    def start(args, env, log_path: Path) -> tuple[subprocess.Popen, object]:
        out = open(log_path, "w")
        proc = subprocess.Popen([str(a) for a in args], cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
        procs.append((proc, out))
        return proc, out

    yield start
    for proc, out in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        out.close()


def wait_for_commands(path: Path, n: int, proc: subprocess.Popen, timeout_s: float = 90.0) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        entries = read_log(path)
        if sum("error" not in e for e in entries) >= n:
            return entries
        assert proc.poll() is None, "the rollout ended before the fault was injected"
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} commands within {timeout_s} s")


def finish(proc: subprocess.Popen, out, log_path: Path, timeout_s: float) -> tuple[int, str, float]:
    t0 = time.monotonic()
    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
        raise AssertionError(f"the rollout did not end within {timeout_s} s:\n{log_path.read_text()[-3000:]}")
    return rc, log_path.read_text(), time.monotonic() - t0


def client_stalls(server: FrankaSimProcess, min_gap_s: float = 0.05) -> str:
    """Gaps in the command stream the server received (the client's 1 kHz loop starved of CPU), for messages."""
    t = server.commands()["t"]
    gaps = np.diff(t)
    big = np.flatnonzero(gaps > min_gap_s)
    return f"command-stream gaps > {min_gap_s * 1000:.0f} ms: " + ", ".join(f"{gaps[i] * 1000:.0f} ms" for i in big)


def settles(read, target, atol: float, timeout_s: float = 3.0) -> bool:
    """Whether ``read()`` comes within ``atol`` of ``target`` within ``timeout_s`` (the server may run slower than
    real time on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if np.abs(np.asarray(read()) - target).max() < atol:
            return True
        time.sleep(0.05)
    return False


def q_c_at(commands: dict, t: float) -> np.ndarray:
    i = min(np.searchsorted(commands["t"], t), len(commands["t"]) - 1)
    return commands["q_c"][i]


# ------------------------------------------------------------------------------------------------ tests


def test_server_serves_arm_and_gripper_to_franky(start_server):
    """The harness: franky reads the joints, a JointMotion moves the simulated arm, franky's Gripper moves."""
    import franky

    server = start_server()
    robot = franky.Robot("127.0.0.1", realtime_config=franky.RealtimeConfig.Ignore)
    robot.relative_dynamics_factor = 0.2
    assert np.abs(np.asarray(robot.current_joint_positions) - HOME).max() > 0.5  # franka-sim's own start pose
    robot.move(franky.JointMotion(list(HOME)))
    target = HOME + np.r_[0.05, 0, 0, 0, 0, 0, 0]
    robot.move(franky.JointMotion(list(target)))
    assert settles(lambda: robot.current_joint_positions, target, atol=5e-3)  # the simulated arm got there
    gripper = franky.Gripper("127.0.0.1")
    assert gripper.move(0.03, 0.05)
    assert settles(lambda: gripper.width, 0.03, atol=2e-3)
    robot = gripper = None  # disconnect (franky closes on destruction)
    time.sleep(0.2)
    server.stop()
    commands = server.commands()
    np.testing.assert_allclose(commands["q_c"][-1], target, atol=1e-6)  # the server got the target itself
    assert [e["width"] for e in server.events() if e.get("command") == "kMove"] == [0.03]


def test_rollout_real_backend_follows_targets(policy, start_server, tmp_path):
    """300 steps at 10 Hz of the trained FDP through --robot.backend=real; the server's arm follows."""
    server = start_server()
    rc, log = run(rollout_args(policy, "--strategy.type=base", "--duration=30"), env(tmp_path), timeout=150)
    assert rc == 0, f"{client_stalls(server)}\n{log[-3000:]}"
    assert "Duration limit reached" in log and "ROBOT FAULT" not in log and "SAFETY STOP" not in log
    accepted, failed, sent = guard_summary(log)
    entries = read_log(tmp_path / "commands.jsonl")
    assert not failed and accepted == sent == len(entries) >= 200  # a few hundred steps, all sent
    server.stop()
    commands, events = server.commands(), server.events()
    streamed = commands["status"] != FINISHED
    assert (commands["status"][streamed] == APPLIED).all()

    # Every 10 Hz target reaches the server: over the next 100 ms its command stream heads towards it.
    targets = np.array([e["target"] for e in entries])
    times = np.array([e["t"] for e in entries])
    closer = [np.linalg.norm(q_c_at(commands, t1) - g) < np.linalg.norm(q_c_at(commands, t0) - g)
              for t0, t1, g in zip(times[:-1], times[1:], targets[:-1], strict=True)
              if np.linalg.norm(q_c_at(commands, t0) - g) > 2e-3]
    assert len(closer) > 100 and np.mean(closer) > 0.8, np.mean(closer)  # 0.94 here: Ruckig carries momentum
    # The simulated arm follows the commanded stream and ends at the last target (disconnect lets it finish).
    assert np.abs(commands["q"] - commands["q_c"])[commands["t"] > times[0]].max() < 0.02
    np.testing.assert_allclose(commands["q_c"][-1], targets[-1], atol=1e-4)
    assert np.abs(commands["q"][-1] - targets[-1]).max() < 0.01
    # The policy's gripper width reached the gripper server.
    widths = [e["width"] for e in events if e.get("command") == "kMove"]
    assert widths and all(abs(w - 0.04) < 0.005 for w in widths)


def test_planted_jump_trips_guard_and_never_reaches_server(policy, start_server, tmp_path):
    server = start_server()
    jump = [0, 0.11, 0, 0, 0, 0, 0]
    rc, log = run(rollout_args(policy, "--strategy.type=base", "--duration=10"),
                  env(tmp_path, jump_at=30, jump=jump), timeout=120)
    assert rc != 0 and "SafetyStopError" in log and "SAFETY STOP: nothing sent" in log, log[-3000:]
    accepted, failed, sent = guard_summary(log)
    assert failed and accepted == sent == 30
    entries = read_log(tmp_path / "commands.jsonl")
    planted = entries[30]
    assert planted["planted"] == "jump" and "SafetyStopError" in planted["error"] and len(entries) == 31
    time.sleep(0.3)
    server.stop()
    commands = server.commands()
    # Server side: no command ever went even halfway towards the planted target, none after the trip.
    jump_target = np.array(planted["target"])
    policy_phase = commands["t"] > entries[0]["t"]  # after homing
    assert commands["q_c"][policy_phase, 1].max() < jump_target[1] - 0.05
    after = commands["t"] > planted["t"] + 0.5
    assert not after.any() or np.abs(np.diff(commands["q_c"][after], axis=0)).max() < 1e-4


def test_server_killed_mid_rollout_ends_episode(policy, start_server, start_rollout, tmp_path):
    server = start_server()
    root = tmp_path / "rec_killed"
    proc, out = start_rollout(rollout_args(policy, *recording_args(root, 60)), env(tmp_path),
                              tmp_path / "rollout.log")
    wait_for_commands(tmp_path / "commands.jsonl", 40, proc)
    server.kill()
    rc, log, took = finish(proc, out, tmp_path / "rollout.log", timeout_s=30)
    assert rc != 0 and took < 20, (rc, took, log[-3000:])
    assert "RobotFaultError" in log and "ROBOT FAULT: lost the connection to the robot" in log, log[-3000:]
    accepted, failed, sent = guard_summary(log)
    assert failed
    entries = read_log(tmp_path / "commands.jsonl")
    assert sum("error" not in e for e in entries) == sent  # nothing sent after the fault
    assert all("RobotFaultError" in e["error"] for e in entries if "error" in e)
    assert len(recorded_frames(root)) == sent  # every frame recorded before the fault is kept


def test_command_stream_cut_ends_episode_then_recovers(policy, start_server, start_rollout, tmp_path):
    server = start_server(enforce_comm_constraints=True)
    root = tmp_path / "rec_cut"
    proc, out = start_rollout(rollout_args(policy, *recording_args(root, 60)), env(tmp_path),
                              tmp_path / "rollout.log")
    wait_for_commands(tmp_path / "commands.jsonl", 40, proc)
    server.cut_commands()
    rc, log, took = finish(proc, out, tmp_path / "rollout.log", timeout_s=30)
    assert rc != 0 and took < 20, (rc, took, log[-3000:])
    assert "ROBOT FAULT: the robot aborted the motion by a reflex" in log, log[-3000:]
    assert "communication_constraints_violation" in log
    accepted, failed, sent = guard_summary(log)
    assert failed and sum("error" not in e for e in read_log(tmp_path / "commands.jsonl")) == sent
    assert len(recorded_frames(root)) == sent
    # Server side: the abort, then no further motion and no further command from that rollout.
    events = server.events()
    abort = next(e for e in events if e["event"] == "abort")
    assert "communication_constraints_violation" in abort["reason"]
    assert not [e for e in events if e["event"] == "move" and e["t"] > abort["t"]]
    commands = server.commands()
    assert not (commands["t"] > abort["t"] + 0.05).any()

    # Next episode: the robot allows recovery; connect() runs franky's error recovery, the rollout completes.
    log_path = tmp_path / "commands2.jsonl"
    rc, log = run(rollout_args(policy, "--strategy.type=base", "--duration=3"), env(tmp_path, log=str(log_path)))
    assert rc == 0 and "Duration limit reached" in log, log[-3000:]
    assert guard_summary(log)[1:] == (False, len(read_log(log_path)))
    assert any(e["event"] == "error_recovery" and e["t"] > abort["t"] for e in server.events())


# What joint 4 walked up to -0.16 rad trips: near its upper limit (-0.1458) the FR3's position-based velocity
# envelope shrinks to 0.036 rad/s, below what franky's deceleration towards the target commands.
ENVELOPE_VIOLATIONS = {"joint_motion_generator_velocity_limits_violation", "joint_velocity_violation",
                       "joint_motion_generator_position_limits_violation"}


# Inside franka-sim's venv: joint 4 ramps to 5 mm/s, one command steps 0.5 mm back (what a stalled client
# loop sends), then the ramp goes on. Prints what the robot state would echo as dq_d / ddq_d after each.
ECHO_PROBE = textwrap.dedent('''
    import json, sys
    sys.path.insert(0, sys.argv[1])
    import franka_sim_server as wrapper
    from franka_sim.limits.checker import ControlMode, MotionLimitChecker
    if sys.argv[2] == "tolerate":
        wrapper._install_hooks(type("Quiet", (), {"event": lambda *a, **k: None})(), 0.2,
                               frozenset(wrapper.TIMING_ARTIFACTS))
    checker = MotionLimitChecker(enforce=False)
    q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    checker.start_motion(ControlMode.POSITION, {"q": q0, "q_d": q0, "dq_d": [0.0] * 7, "ddq_d": [0.0] * 7,
                                                "dq": [0.0] * 7}, motion_id=1)
    position, velocity, echoes = q0[3], 0.0, []
    for i in range(1, 12):
        velocity = min(velocity + 0.001, 0.005)
        position += velocity * 0.001
        q = list(q0)
        q[3] = position - (0.0005 if i == 8 else 0.0)
        checker.absorb_command({"message_id": i, "q_c": q, "motion_generation_finished": False,
                                "torque_command_finished": False}, q0, fresh=True, enforce=False)
        dq_d, ddq_d = checker.applied_derivatives()
        echoes.append([dq_d[3], ddq_d[3]])
    print(json.dumps(echoes))
''')


def test_a_tolerated_timing_artifact_is_echoed_as_the_last_clean_derivatives():
    """franky seeds each new waypoint's plan from the echoed dq_d / ddq_d: a tolerated kink must not reach it.

    Unhooked (enforcement off) the one backward step echoes -0.495 rad/s and -500 / +1000 rad/s^2; a plan
    seeded from that ran joint 4 away from its target until the velocity limit aborted the motion.
    """
    python = ensure_server_venv() / "bin" / "python"

    def echoes(mode):
        out = subprocess.run([str(python), "-c", ECHO_PROBE, str(Path(__file__).parent), mode],
                             capture_output=True, text=True, timeout=120, check=True)
        return np.array(json.loads(out.stdout.strip().splitlines()[-1]))

    raw, tolerated = echoes("raw"), echoes("tolerate")
    np.testing.assert_allclose(raw[:7], tolerated[:7])  # identical until the kink
    assert raw[7, 0] < -0.4 and abs(raw[7, 1]) > 400 and abs(raw[8, 1]) > 900  # the kink, echoed
    np.testing.assert_allclose(tolerated[7:], [[0.005, 0.0]] * 4, atol=1e-9)  # the clean ramp, echoed


def test_target_rejected_by_robot_ends_episode(policy, start_server, tmp_path):
    """Joint 4 walked towards its upper limit in guard-accepted steps: the robot's own motion limits abort.

    The discontinuity classes that this 2-core machine's starved 1 kHz loops produce against a conforming
    client are tolerated (logged, not enforced), so the reflex is the one the walk causes. The walk starts
    at the first command: every target is the measured joints plus at most 0.09 rad on joint 4, so a
    simulated arm lagging the policy (late states on a loaded machine) cannot trip the guard first.
    """
    server = start_server(enforce_motion_limits=True, tolerate=TIMING_ARTIFACTS)
    root = tmp_path / "rec_rejected"
    plant = dict(walk_at=0, walk_joint=3, walk_to=-0.16, walk_step=0.09)
    rc, log = run(rollout_args(policy, *recording_args(root, 30)), env(tmp_path, **plant), timeout=150)
    assert rc != 0 and "ROBOT FAULT: the robot aborted the motion by a reflex" in log, log[-3000:]
    abort = next(e for e in server.events() if e["event"] == "abort")
    names = abort["reason"].split(":")[0].split("+")
    assert set(names) <= ENVELOPE_VIOLATIONS, abort["reason"]
    for name in names:  # the robot's error names reach the client's message
        assert f'"{name}"' in log, name
    accepted, failed, sent = guard_summary(log)
    assert failed and "SAFETY STOP" not in log  # the guard accepted every target; the robot refused
    entries = read_log(tmp_path / "commands.jsonl")
    assert sum("error" not in e for e in entries) == sent and len(recorded_frames(root)) == sent
    assert entries and all(e["planted"] == "walk" for e in entries)
    assert max(e["target"][3] for e in entries) > -0.5  # the reflex came once joint 4 neared its limit
    assert entries[-1]["t"] - entries[0]["t"] < 15  # bounded: the episode was 30 s
    assert not [e for e in server.events() if e["event"] == "move" and e["t"] > abort["t"]]


def test_reset_episode_recovers_in_process(start_server):
    """FR3.reset_episode(): franky's error recovery after a reflex, a reconnect after the server restarted."""
    from lerobot_fdp.robots import FR3, FR3Config, RobotFaultError

    server = start_server(enforce_comm_constraints=True)
    robot = FR3(FR3Config(backend="real", robot_ip="127.0.0.1", ignore_realtime=True, id="loopback"))
    robot.connect()
    robot.reset_episode()  # home

    def step():
        q = robot.read_joint_positions()
        robot.send_action({**dict(zip(JOINT_KEYS, q + np.r_[0.02, 0, 0, 0, 0, 0, 0], strict=True)), GRIPPER_KEY: 0.04})
        time.sleep(0.1)

    for _ in range(5):
        step()
    server.cut_commands()
    time.sleep(0.5)
    with pytest.raises(RobotFaultError, match="communication_constraints_violation"):
        for _ in range(10):
            step()
    assert robot.episode_failed
    n_commands = server.commands()["t"].size
    with pytest.raises(RobotFaultError):
        step()  # latched: nothing is sent
    time.sleep(0.2)
    assert server.commands()["t"].size == n_commands

    robot.reset_episode()  # error recovery + home
    assert not robot.episode_failed
    step()
    np.testing.assert_allclose(robot.read_joint_positions(), HOME, atol=0.05)

    server.kill()
    with pytest.raises(RobotFaultError, match="lost the connection"):
        for _ in range(40):
            step()
    start_server()  # the robot is back: reset_episode reconnects
    robot.reset_episode()
    step()
    assert not robot.episode_failed
    robot.disconnect()
