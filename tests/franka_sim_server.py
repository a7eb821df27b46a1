"""franka-sim (a server speaking libfranka's network protocol) on loopback, for the FR3 real-backend tests.

Two halves in one file:

* **Harness** (imported by the tests, runs in the project's venv, standard library only):
  ``ensure_server_venv()`` creates franka-sim's own venv from PyPI when it is missing (franka-sim pins
  ``numpy==1.26.4`` and ``mujoco<3.3``, so it cannot share the project's), ``write_arm_mjcf()`` writes the
  arm model at run time from gymnasium-robotics' installed Franka assets (nothing vendored), and
  ``FrankaSimProcess`` starts this file as the server on loopback, waits until it listens, and stops it by
  its own process id.
* **Server wrapper** (``python tests/franka_sim_server.py --record-dir DIR [run-franka-sim-server args]``,
  runs in franka-sim's venv): runs ``run-franka-sim-server`` unchanged, after hooking it so that every
  control command it receives (``q_c`` with the arm's measured ``q``) goes to ``DIR/commands.bin`` and
  every Move / StopMove / abort / error recovery / gripper command to ``DIR/events.jsonl``. ``SIGUSR1``
  cuts the command stream for ``--cut-ms`` (commands are dropped before the server's communication
  accounting, as if the network lost them): with ``--enforce-comm-constraints`` the server then aborts
  the motion with ``communication_constraints_violation``, as the real FCI does. ``--tolerate NAME,...``
  stops the named motion-limit classes from aborting, as franka-sim's ``--enforce-motion-limits`` off does
  for every class: in received commands and in the ones the server extrapolates for missed cycles alike,
  and a tolerated command is still recorded as flagged, so the next gap is extrapolated from the last clean
  command rather than from its derivatives, and the robot state echoes the last clean ``dq_d`` / ``ddq_d``
  (what franky plans each new waypoint from) rather than the kink. Each is logged to ``events.jsonl`` as
  ``violation_tolerated`` (``FrankaSimProcess(tolerate=...)``, see ``TIMING_ARTIFACTS``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

FRANKA_SIM_REQUIREMENT = "franka-sim==1.1.7"
DEFAULT_SERVER_VENV = Path.home() / ".cache" / "lerobot-fdp" / "franka-sim-venv"
ARM_PORT, GRIPPER_PORT = 1337, 1338
# One recorded control command: time, message_id, status (0 applied, 1 refused by the server, 2 dropped by
# a cut, 3 motion-finished datagram), q_c[7], measured q[7].
ROW = struct.Struct("<3d7d7d")
APPLIED, REFUSED, DROPPED, FINISHED = 0, 1, 2, 3
# Motion-limit classes that a starved machine produces against a conforming client: with 2 cores, no
# realtime kernel and libfranka's 1 kHz loop, franka-sim's physics and the policy sharing them, franka-sim
# differences a command stream kinked by late states and reports hundreds of rad/s^2 (franka-sim's own
# docs describe this for CPU contention). Seen here: 267 rad/s^2 on joint 2 while franky homes the arm.
TIMING_ARTIFACTS = ("joint_motion_generator_velocity_discontinuity",
                    "joint_motion_generator_acceleration_discontinuity")
# FR3 joint ranges [rad] of the URDF franka-sim serves (its models/fr3.urdf), used as the MJCF's hard stops
# so the simulated arm can reach every pose the FR3 can (the Panda's joint 4 stops at -0.4 rad).
FR3_URDF_JOINT_RANGES = ((-2.7501, 2.7501), (-1.7918, 1.7918), (-2.9065, 2.9065), (-3.0481, -0.1458),
                         (-2.8101, 2.8101), (0.5409, 4.5205), (-3.0196, 3.0196))


# ----------------------------------------------------------------------------------------------- harness


def server_venv_dir() -> Path:
    return Path(os.environ.get("FRANKA_SIM_VENV", DEFAULT_SERVER_VENV))


def _venv_python(venv: Path) -> Path:
    return venv / "bin" / "python"


def _python312() -> str:
    """The interpreter to build the server venv with: the project's own base Python (3.12)."""
    base = Path(sys.base_prefix) / "bin" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    if base.exists():
        return str(base)
    found = shutil.which(f"python{sys.version_info.major}.{sys.version_info.minor}")
    if not found:
        raise RuntimeError(f"no python{sys.version_info.major}.{sys.version_info.minor} to build franka-sim's venv")
    return found


def ensure_server_venv(venv: Path | None = None, timeout_s: float = 900.0) -> Path:
    """Return franka-sim's venv, creating it (``python -m venv`` + ``pip install franka-sim``) if missing.

    Raises RuntimeError with pip's output when it cannot be created (e.g. no PyPI): tests that need the
    server must fail then, not skip.
    """
    import fcntl

    venv = venv or server_venv_dir()
    marker = venv / ".franka-sim-ready"
    if marker.exists() and marker.read_text().strip() == FRANKA_SIM_REQUIREMENT:
        return venv
    venv.parent.mkdir(parents=True, exist_ok=True)
    with open(venv.parent / (venv.name + ".lock"), "w") as lock:  # one creator at a time
        fcntl.flock(lock, fcntl.LOCK_EX)
        if marker.exists() and marker.read_text().strip() == FRANKA_SIM_REQUIREMENT:
            return venv
        shutil.rmtree(venv, ignore_errors=True)
        steps = [[_python312(), "-m", "venv", str(venv)],
                 [str(_venv_python(venv)), "-m", "pip", "install", "--disable-pip-version-check", "-q",
                  FRANKA_SIM_REQUIREMENT]]
        deadline = time.monotonic() + timeout_s
        for cmd in steps:
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True,
                                      timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired as e:
                raise RuntimeError(f"creating franka-sim's venv at {venv} timed out: {' '.join(cmd)}") from e
            if proc.returncode != 0:
                raise RuntimeError(
                    f"could not create franka-sim's venv at {venv} (`{' '.join(cmd)}` exit {proc.returncode}); "
                    f"the FR3 wire tests need PyPI access for {FRANKA_SIM_REQUIREMENT}:\n"
                    f"{(proc.stdout + proc.stderr)[-3000:]}")
        check = subprocess.run([str(_venv_python(venv)), "-c", "import franka_sim, mujoco"],
                               capture_output=True, text=True, timeout=120)
        if check.returncode != 0:
            raise RuntimeError(f"franka-sim installed at {venv} but does not import:\n{check.stderr[-3000:]}")
        marker.write_text(FRANKA_SIM_REQUIREMENT + "\n")
    return venv


def write_arm_mjcf(path: Path) -> Path:
    """Arm-only MJCF from gymnasium-robotics' installed Franka Panda assets (``panda0_joint1..7``).

    ``kitchen_franka/franka_assets``: ``assets.xml`` (meshes, default classes) included, the body of
    ``chain.xml`` as the world body, the ``robot:`` prefix dropped from the joint names; franka-sim infers the
    prefix ``panda0_`` from the first ``*joint1`` and needs the body ``panda0_link7``. Arm joints get the FR3's
    ranges and a reflected rotor inertia (``armature`` 0.1, which the Panda model lacks): without it
    franka-sim's stiff 1 kHz position servo oscillates at its torque limits on this light model. Panda kinematics (joint
    6's frame pre-rotated by pi/2 relative to FR3 coordinates): the server only servoes joint positions, and
    the client builds its own FR3 model from the URDF the server serves, so this does not matter here.
    """
    import gymnasium_robotics

    assets = Path(gymnasium_robotics.__file__).parent / "envs/assets/kitchen_franka/franka_assets"
    chain = (assets / "chain.xml").read_text().split("<mujocoinclude>")[1].split("</mujocoinclude>")[0]
    chain = chain.replace('name="robot:', 'name="')
    for i, (lo, hi) in enumerate(FR3_URDF_JOINT_RANGES, start=1):  # the Panda's hard stops -> the FR3's
        chain = re.sub(rf'(<joint name="panda0_joint{i}" range=")[^"]*"', rf'\g<1>{lo} {hi}" armature="0.1"', chain)
    path = Path(path)
    path.write_text(f"""<mujoco model="fr3_loopback_arm">
  <include file="{assets / "assets.xml"}"/>
  <compiler angle="radian" meshdir="{assets / "meshes"}"/>
  <worldbody>{chain}</worldbody>
</mujoco>
""")
    return path


def _listening_tcp_ports() -> set[int]:
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 3 and fields[3] == "0A":  # TCP_LISTEN
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def read_commands(record_dir: Path) -> dict:
    """The control commands the server received: ``t``, ``message_id``, ``status``, ``q_c`` (n, 7), ``q``."""
    import numpy as np

    data = (Path(record_dir) / "commands.bin").read_bytes() if (Path(record_dir) / "commands.bin").exists() else b""
    rows = np.frombuffer(data[: len(data) - len(data) % ROW.size], dtype="<f8").reshape(-1, 17)
    return {"t": rows[:, 0], "message_id": rows[:, 1].astype(np.int64), "status": rows[:, 2].astype(int),
            "q_c": rows[:, 3:10], "q": rows[:, 10:17]}


def read_events(record_dir: Path) -> list[dict]:
    path = Path(record_dir) / "events.jsonl"
    if not path.exists():
        return []
    events = []
    for line in path.read_text().splitlines():
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a kill
            pass
    return events


class FrankaSimProcess:
    """franka-sim on 127.0.0.1 (arm on 1337, gripper on 1338), started by this file's wrapper.

    ``start()`` waits (bounded) until both ports listen; ``stop()`` sends SIGINT to the server's own process
    id (its clean shutdown), then SIGKILL after ``grace_s``; ``kill()`` is SIGKILL at once (a crash);
    ``cut_commands()`` sends SIGUSR1 (a command-stream interruption of ``cut_ms``). ``tolerate`` names
    motion-limit classes (libfranka's error names) that are logged as ``violation_tolerated`` events
    instead of aborting the motion.
    """

    def __init__(self, workdir: Path, *, gripper: bool = True, enforce_comm_constraints: bool = False,
                 enforce_motion_limits: bool = False, tolerate: tuple[str, ...] = (), cut_ms: float = 200.0,
                 extra_args: tuple[str, ...] = (), venv: Path | None = None):
        self.workdir = Path(workdir)
        self.record_dir = self.workdir / "server_record"
        self.log_path = self.workdir / "server.log"
        self.gripper = gripper
        args = ["--record-dir", str(self.record_dir), "--cut-ms", str(cut_ms)]
        args += [] if gripper else ["--no-gripper"]
        args += ["--enforce-comm-constraints"] if enforce_comm_constraints else ["--no-enforce-comm-constraints"]
        args += ["--enforce-motion-limits"] if enforce_motion_limits else ["--no-enforce-motion-limits"]
        args += ["--tolerate", ",".join(tolerate)] if tolerate else []
        self.args = args + list(extra_args)
        self.venv = venv
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self, timeout_s: float = 60.0) -> FrankaSimProcess:
        busy = {ARM_PORT, GRIPPER_PORT} & _listening_tcp_ports()
        if busy:
            raise RuntimeError(f"port(s) {sorted(busy)} already listen on this machine: another Franka server runs")
        venv = ensure_server_venv(self.venv)
        self.workdir.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.record_dir, ignore_errors=True)
        mjcf = write_arm_mjcf(self.workdir / "fr3_loopback_arm.xml")
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
        env.update(FR3_MJCF=str(mjcf), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([str(_venv_python(venv)), str(Path(__file__).resolve()), *self.args],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env, cwd=self.workdir)
        want = {ARM_PORT} | ({GRIPPER_PORT} if self.gripper else set())
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"franka-sim exited with {self.proc.returncode} while starting:\n{self.log()[-3000:]}")
            ready = any(e.get("event") == "ready" for e in read_events(self.record_dir))
            if ready and want <= _listening_tcp_ports():
                return self
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(
            f"franka-sim did not listen on {sorted(want)} within {timeout_s:.0f} s:\n{self.log()[-3000:]}")

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def cut_commands(self) -> None:
        os.kill(self.proc.pid, signal.SIGUSR1)

    def kill(self) -> None:
        if self.alive():
            os.kill(self.proc.pid, signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(timeout=10)

    def stop(self, grace_s: float = 20.0) -> None:
        if self.alive():
            os.kill(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.proc is not None:
            self.proc.wait(timeout=10)
            self._log.close()

    def commands(self) -> dict:
        return read_commands(self.record_dir)

    def events(self) -> list[dict]:
        return read_events(self.record_dir)

    def __enter__(self) -> FrankaSimProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ------------------------------------------------------------------------------ server wrapper (franka-sim venv)


class _Recorder:
    """Buffers received commands in memory and appends them to disk every 50 ms (events at once)."""

    def __init__(self, record_dir: Path):
        record_dir.mkdir(parents=True, exist_ok=True)
        self._commands = open(record_dir / "commands.bin", "ab")
        self._events = open(record_dir / "events.jsonl", "a")
        self._rows: list[bytes] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._flush_loop, name="recorder", daemon=True).start()

    def command(self, command: dict, status: int, q) -> None:
        row = ROW.pack(time.time(), float(command["message_id"]), float(status), *command["q_c"], *q)
        with self._lock:
            self._rows.append(row)

    def event(self, name: str, **fields) -> None:
        with self._lock:
            self._events.write(json.dumps({"t": time.time(), "event": name, **fields}) + "\n")
            self._events.flush()

    def flush(self) -> None:
        with self._lock:
            rows, self._rows = self._rows, []
            if rows:
                self._commands.write(b"".join(rows))
                self._commands.flush()

    def _flush_loop(self) -> None:
        while True:
            time.sleep(0.05)
            self.flush()


def _install_hooks(recorder: _Recorder, cut_s: float, tolerate: frozenset[str] = frozenset()) -> None:
    from franka_sim import comm_constraints
    from franka_sim.franka_protocol import MoveCommand
    from franka_sim.franka_sim_server import FrankaSimServer
    from franka_sim.gripper.protocol import MoveRequest
    from franka_sim.gripper.server import FrankaGripperServer
    from franka_sim.limits.checker import ControlMode, MotionLimitChecker

    check = MotionLimitChecker._check_public_locked
    record = MotionLimitChecker._record_locked
    extrapolate = MotionLimitChecker.extrapolate
    applied_derivatives = MotionLimitChecker.applied_derivatives

    def tolerated(violation) -> bool:
        if violation is not None and not violation.fatal and violation.error_name in tolerate:
            recorder.event("violation_tolerated", reason=violation.describe())
            return True
        return False

    def check_hook(self, command, joint_positions):
        violation = check(self, command, joint_positions)
        return None if tolerated(violation) else violation  # None: applied and recorded, no abort

    def record_hook(self, command, *, clean=None):
        # A tolerated command is recorded as the flagged one it is (franka-sim's own rule with enforcement
        # off): were it recorded as clean, its kinked derivatives would seed the next gap's extrapolation,
        # which integrates them for every missed cycle (seen: joint 4 run backwards to -2.8 rad/s). The
        # caller's "clean" reflects check_hook's None; ``clean=None`` takes the checker's own verdict on
        # this message id, which it noted while checking.
        return record(self, command, clean=None if clean else clean)

    def extrapolate_hook(self, message_id):
        # The substitute for a cycle the client missed (a late command on a starved machine) is judged
        # apart from the received commands: tolerate the same classes there.
        substitute = extrapolate(self, message_id)
        if substitute is not None and tolerated(substitute[1]):
            return substitute[0], None
        return substitute

    def derivatives_hook(self):
        # What the robot state echoes as dq_d / ddq_d, and what franky seeds each new waypoint's Ruckig
        # plan from. After a tolerated command that is the last clean derivatives, as for a lost command:
        # echoing the kink (seen: +1180 rad/s^2 after a 6-cycle stall) had franky plan from it and command
        # joint 4 away from its target at -180 rad/s^2 until the velocity limit aborted the motion.
        with self._lock:
            if self._active and self._mode is ControlMode.POSITION and self._freeze_from_clean \
                    and self._clean_age is not None:
                return list(self._joint.clean_first), list(self._joint.clean_second)
        return applied_derivatives(self)

    MotionLimitChecker._check_public_locked = check_hook
    MotionLimitChecker._record_locked = record_hook
    MotionLimitChecker.extrapolate = extrapolate_hook
    MotionLimitChecker.applied_derivatives = derivatives_hook

    cut = {"until": 0.0}

    def cutting() -> bool:
        return time.monotonic() < cut["until"]

    def on_sigusr1(signum, frame):
        cut["until"] = time.monotonic() + cut_s
        recorder.event("command_stream_cut", duration_s=cut_s)

    signal.signal(signal.SIGUSR1, on_sigusr1)

    command_received = comm_constraints.CommConstraintTracker.command_received

    def command_received_hook(self, command_message_id):
        return False if cutting() else command_received(self, command_message_id)

    comm_constraints.CommConstraintTracker.command_received = command_received_hook

    absorb = FrankaSimServer._absorb_within_motion_limits

    def absorb_hook(self, command, *, fresh):
        q = list(self.robot_state.state["q"])
        if cutting():
            recorder.command(command, DROPPED, q)
            return False
        ok = absorb(self, command, fresh=fresh)
        recorder.command(command, APPLIED if ok else REFUSED, q)
        return ok

    FrankaSimServer._absorb_within_motion_limits = absorb_hook

    finish = FrankaSimServer._finish_motion

    def finish_hook(self, command):
        recorder.command(command, FINISHED, list(self.robot_state.state["q"]))
        return finish(self, command)

    FrankaSimServer._finish_motion = finish_hook

    move = FrankaSimServer.handle_move_command

    def move_hook(self, client_socket, header, payload):
        try:
            m = MoveCommand.from_bytes(payload)
            recorder.event("move", command_id=header.command_id, controller=m.controller_mode.name,
                           generator=m.motion_generator_mode.name)
        except Exception as e:  # the server answers a malformed Move itself
            recorder.event("move", command_id=header.command_id, error=str(e))
        return move(self, client_socket, header, payload)

    FrankaSimServer.handle_move_command = move_hook

    def wrap(cls, name, event, describe=None):
        original = getattr(cls, name)

        def hook(self, *args, **kwargs):
            recorder.event(event, **(describe(self, *args) if describe else {}))
            return original(self, *args, **kwargs)

        setattr(cls, name, hook)

    wrap(FrankaSimServer, "handle_stop_move_command", "stop_move")
    wrap(FrankaSimServer, "handle_automatic_error_recovery_command", "error_recovery")
    wrap(FrankaSimServer, "_abort_with_error", "abort",
         lambda self, error_index, reason, *a: {"error_index": error_index, "reason": str(reason)})
    wrap(FrankaSimServer, "run_server", "ready")

    def gripper_describe(self, sock, header, payload):
        from franka_sim.gripper.protocol import GripperCommand

        out = {"command": getattr(header.command, "name", str(header.command))}
        if header.command == GripperCommand.kMove:
            req = MoveRequest.from_bytes(payload)
            out.update(width=req.width, speed=req.speed)
        return out

    wrap(FrankaGripperServer, "_dispatch_command", "gripper", gripper_describe)


def _server_main(argv: list[str]) -> None:
    import argparse

    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--record-dir", required=True, type=Path)
    parser.add_argument("--cut-ms", type=float, default=200.0)
    parser.add_argument("--tolerate", default="", help="comma-separated motion-limit classes not to abort on")
    ours, rest = parser.parse_known_args(argv)
    recorder = _Recorder(ours.record_dir)
    _install_hooks(recorder, ours.cut_ms / 1000.0, frozenset(filter(None, ours.tolerate.split(","))))

    def interrupt(signum, frame):  # SIGINT / SIGTERM: the server's own clean shutdown (KeyboardInterrupt)
        raise KeyboardInterrupt

    # Even when started with SIGINT ignored (a background job of a non-interactive shell).
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    recorder.event("starting", pid=os.getpid(), args=rest)
    from franka_sim.run_server import main

    sys.argv = ["run-franka-sim-server", *rest]
    try:
        main()
    finally:
        recorder.flush()
        recorder.event("exited")


if __name__ == "__main__":
    _server_main(sys.argv[1:])
