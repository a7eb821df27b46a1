"""``lerobot-fdp-robot-client`` checks every action chunk before any of it is queued.

The real client class (``make_client_classes``) and its ``run`` drive a small fake robot; the policy server
is a scripted stub behind the client's own failure-reporting stub wrapper, answering observations with
chunks (LeRobot's ``TimedAction`` list, pickled as LeRobot's server sends it). A chunk of
the wrong width or with a non-finite value is a server fault (the episode failed, the guard latched,
nothing of it sent); a chunk that queues no action (every timestep already executed) does not keep the
watchdog quiet.
"""

from __future__ import annotations

import logging
import pickle
import signal
import threading
import time
from dataclasses import dataclass

import pytest
import torch
from lerobot.async_inference import robot_client as lerobot_client
from lerobot.async_inference.helpers import TimedAction
from lerobot.robots.config import RobotConfig
from lerobot.transport import services_pb2

from lerobot_fdp.deploy.robot_client import PROGRAM, make_client_classes, run
from lerobot_fdp.robots.safety import JointDeltaGuard

KEYS = [f"joint_{i}.pos" for i in range(1, 8)]
FPS, CHUNK = 20, 4
BOUND = 0.3  # the watchdog's where the test is of it (3 control periods: 0.15 s); elsewhere the default, 2 s
GOOD = 0.01  # a good action at timestep t is GOOD * t on every joint: tells who sent what
BAD = 100.0  # a bad chunk's finite values
END_AFTER_S = 6.0  # the test ends the run (as Ctrl-C would) if the client did not


if "fake_chunk_arm" not in RobotConfig.get_known_choices():

    @RobotConfig.register_subclass("fake_chunk_arm")
    @dataclass
    class FakeChunkArmConfig(RobotConfig):
        pass

FakeChunkArmConfig = RobotConfig.get_choice_class("fake_chunk_arm")


class FakeArm:
    """7 joint positions, observed and commanded; every command recorded with its time."""

    name = "fake_chunk_arm"

    def __init__(self):
        self.guard = JointDeltaGuard(lower=None, upper=None)
        self.sent: list[tuple[float, dict]] = []
        self.connected = False

    observation_features = dict.fromkeys(KEYS, float)
    action_features = dict.fromkeys(KEYS, float)

    def connect(self, calibrate: bool = True):
        self.connected = True

    def disconnect(self):
        self.connected = False

    def get_observation(self):
        return dict.fromkeys(KEYS, 0.0)

    def send_action(self, action):
        self.sent.append((time.time(), dict(action)))
        return action


class ScriptedServer:
    """LeRobot's server's four calls; answers the n-th observation (n = 0, 1, ...; at timestep t) with
    ``script(t, n)``: a list of (timestep, action) pairs, or None for no answer. (Every observation, not only
    LeRobot's must-go ones: LeRobot's client clears its must-go flag after the call returns, so a server
    answering at once could have it set again before, and a must-go-only server would then starve.)"""

    def __init__(self, script):
        self.script = script
        self.pending: list[bytes] = []
        self.observations = self.answered = 0
        self.lock = threading.Lock()

    def Ready(self, request, **kwargs):
        return services_pb2.Empty()

    def SendPolicyInstructions(self, request, **kwargs):
        return services_pb2.Empty()

    def SendObservations(self, chunks, timeout=None):
        observation = pickle.loads(b"".join(chunk.data for chunk in chunks))  # nosec: our own client's
        with self.lock:
            chunk = self.script(observation.get_timestep(), self.observations)
            self.observations += 1
            if chunk is not None:
                self.answered += 1
                self.pending.append(pickle.dumps([TimedAction(timestamp=time.time(), timestep=t, action=a)
                                                  for t, a in chunk]))
        return services_pb2.Empty()

    def GetActions(self, request, **kwargs):
        with self.lock:
            data = self.pending.pop(0) if self.pending else b""
        if not data:
            time.sleep(0.005)
        return services_pb2.Actions(data=data)


def good(t0, n=0):
    """As LeRobot's server answers an observation at timestep t0: actions for t0 .. t0 + CHUNK - 1."""
    return [(t, torch.full((7,), GOOD * t)) for t in range(t0, t0 + CHUNK)]


def bad(values):
    """A chunk for the next timesteps whose actions are ``values(t)``."""
    return lambda t0, n=0: [(t, values(t)) for t in range(t0 + 1, t0 + 1 + CHUNK)]


def drive(monkeypatch, script, until=lambda robot, client: False, server_timeout_s=None):
    """``run`` the real client on the fake arm; it ends by itself (a fault), on ``until``, or after
    END_AFTER_S. (exit status, client, robot, server)."""
    robot, server = FakeArm(), ScriptedServer(script)
    monkeypatch.setattr(lerobot_client, "make_robot_from_config", lambda config: robot)
    config_class, client_class = make_client_classes()
    built = []

    class ScriptedClient(client_class):
        def __init__(self, config):
            super().__init__(config)
            self.stub = type(self.stub)(server, self)  # the client's own wrapper, around the script
            built.append(self)

    cfg = config_class(robot=FakeChunkArmConfig(), server_address="127.0.0.1:1", policy_type="fdp",
                       pretrained_name_or_path="unused", actions_per_chunk=CHUNK, fps=FPS, task="t",
                       server_timeout_s=server_timeout_s)

    def end():
        deadline = time.monotonic() + END_AFTER_S
        while time.monotonic() < deadline and not (built and (not built[0].running or until(robot, built[0]))):
            time.sleep(0.01)
        if built:
            built[0].shutdown_event.set()

    ender = threading.Thread(target=end, daemon=True)
    ender.start()
    status = run(cfg, ScriptedClient)
    ender.join()
    return status, built[0], robot, server


def sent_values(robot):
    return [action["joint_1.pos"] for _, action in robot.sent]


@pytest.fixture
def log(caplog):
    caplog.set_level(logging.INFO, logger=PROGRAM)
    return caplog


def assert_failed_holding(status, client, robot, log, message):
    assert status == 1
    assert client.fault is not None and message in client.fault, client.fault
    assert f"POLICY SERVER LOST: {client.fault}. Dropped " in log.text
    assert robot.guard.tripped and robot.guard.episode_failed
    assert "policy server lost: " in robot.guard.failure_reason
    assert all(value < BAD for value in sent_values(robot))  # nothing of the bad chunk reached the robot
    assert all(at <= client.fault_at for at, _ in robot.sent)  # nothing at all after the fault


def test_good_chunks_are_queued_and_executed_in_order(monkeypatch, log):
    status, client, robot, _ = drive(monkeypatch, good, until=lambda robot, client: len(robot.sent) >= 10)
    assert status == 0 and client.fault is None and not robot.guard.tripped
    values = sent_values(robot)
    assert len(values) >= 10 and values == sorted(values)  # timestep after timestep
    assert values[:CHUNK] == pytest.approx([GOOD * t for t in range(CHUNK)])
    assert client.n_executed == len(robot.sent) and client.n_chunks >= 10 // CHUNK


@pytest.mark.parametrize("first", [True, False], ids=["first-chunk", "after-a-good-chunk"])
def test_a_chunk_with_a_nan_is_a_server_fault_and_none_of_it_is_sent(first, monkeypatch, log):
    def with_nan(t):
        action = torch.full((7,), BAD)
        if t % CHUNK == 2:
            action[3] = float("nan")
        return action

    after = 2  # observations at timesteps before this are answered with good chunks
    script = bad(with_nan) if first else (lambda t, n: good(t) if t < after else bad(with_nan)(t))
    status, client, robot, _ = drive(monkeypatch, script)
    assert_failed_holding(status, client, robot, log, "action chunk from the policy server at 127.0.0.1:1 has "
                                                      "non-finite values at action ")
    assert "dim 3 (joint_4.pos=nan;" in client.fault
    if first:
        assert robot.sent == []
    else:  # good actions went out in order up to the bad chunk (the good ones still queued then dropped)
        values = sent_values(robot)
        assert after <= len(values) <= after + CHUNK - 1
        assert values == pytest.approx([GOOD * t for t in range(len(values))])


@pytest.mark.parametrize("width", [6, 8])
def test_a_chunk_of_the_wrong_width_is_a_server_fault_naming_both_widths(width, monkeypatch, log):
    status, client, robot, _ = drive(monkeypatch, bad(lambda t: torch.full((width,), BAD)))
    assert_failed_holding(status, client, robot, log, f"has {width} values per action, the robot "
                                                      f"'fake_chunk_arm' takes 7 (joint_1.pos, ")
    assert robot.sent == []


def test_chunks_of_only_executed_timesteps_do_not_keep_the_watchdog_quiet(monkeypatch, log):
    """After one good chunk (timesteps 0-3) the server answers every observation at timestep t >= 3 with
    actions for t-3..t, all executed already: LeRobot's client drops them, the robot executes nothing, and
    the watchdog's bound runs from the last command."""
    def script(t0, n):
        if n == 0:
            return good(0)
        if t0 >= CHUNK - 1:
            return [(t, torch.full((7,), GOOD * t)) for t in range(t0 - CHUNK + 1, t0 + 1)]
        return None  # the good chunk is being executed

    status, client, robot, server = drive(monkeypatch, script, server_timeout_s=BOUND)
    assert status == 1 and client.fault is not None, "the watchdog never fired"
    assert "no action chunk from the policy server at 127.0.0.1:1" in client.fault
    assert ("chunks received since the last that queued an action held only actions for timesteps already "
            "executed") in client.fault
    assert server.answered >= 3 and client.n_stale_chunks >= 2  # it kept answering
    assert client.n_chunks == 1 and len(robot.sent) == CHUNK
    last_command = robot.sent[-1][0]
    assert BOUND < client.fault_at - last_command < BOUND + 1.0, client.fault_at - last_command
    assert robot.guard.tripped


# --- Ctrl-C between accepting, sending and counting a command (the counts in the summaries agree) -------------


def test_ctrl_c_in_the_middle_of_a_command_lets_it_finish_and_be_counted(monkeypatch, log):
    """SIGINT while the robot sends the 3rd command: it is sent and counted, then the client stops."""
    send = FakeArm.send_action

    def send_then_interrupt(robot, action):
        result = send(robot, action)
        if len(robot.sent) == 3:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C would, between the send and the client's count
        return result

    monkeypatch.setattr(FakeArm, "send_action", send_then_interrupt)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    status, client, robot, _ = drive(monkeypatch, good)
    assert status == 0 and "stopped by the operator" in log.text and client.fault is None
    assert client.n_executed == len(robot.sent) == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back


def test_ctrl_c_while_the_fr3_sends_a_command_leaves_accepted_equal_to_sent(monkeypatch):
    from lerobot_fdp.robots.fr3 import FR3, FR3Config
    from lerobot_fdp.robots.fr3.fr3 import GRIPPER_KEY, JOINT_KEYS

    robot = FR3(FR3Config(backend="sim", sim_cameras=[], id="sigint"))
    robot.connect()
    command = robot.backend.command

    def interrupted(joints, gripper):
        signal.raise_signal(signal.SIGINT)  # Ctrl-C after the guard accepted the target
        command(joints, gripper)

    monkeypatch.setattr(robot.backend, "command", interrupted)
    action = {**dict(zip(JOINT_KEYS, robot.read_joint_positions(), strict=True)), GRIPPER_KEY: 0.08}
    with pytest.raises(KeyboardInterrupt):
        robot.send_action(action)
    assert robot.guard.n_accepted == robot.n_sent == 1  # sent whole, then interrupted
    robot.disconnect()


def test_sigint_deferred_delivers_each_ctrl_c_after_the_block_to_the_handler_it_replaced():
    from lerobot_fdp.robots.safety import sigint_deferred

    calls = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: calls.append(signum))
    try:
        with sigint_deferred():
            with sigint_deferred():  # nested: the inner hands it to the outer
                signal.raise_signal(signal.SIGINT)
            assert calls == []
        assert calls == [signal.SIGINT]  # delivered once the block ended
        with sigint_deferred():
            signal.raise_signal(signal.SIGINT)
            assert calls == [signal.SIGINT]
            signal.raise_signal(signal.SIGINT)  # a second Ctrl-C inside the block: both delivered at once
            assert calls == [signal.SIGINT] * 3
        assert calls == [signal.SIGINT] * 3  # and not again at the end
        in_a_thread = []
        thread = threading.Thread(target=lambda: in_a_thread.append(sigint_deferred().__enter__()._previous))
        thread.start()
        thread.join()
        assert in_a_thread == [None]  # outside the main thread it changes nothing
    finally:
        signal.signal(signal.SIGINT, previous)
