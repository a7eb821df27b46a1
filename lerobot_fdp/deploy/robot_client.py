"""``lerobot-fdp-robot-client``: LeRobot's async-inference robot client, stopping safely when the server goes.

    lerobot-fdp-robot-client --robot.type=fr3 --robot.backend=sim --server_address=127.0.0.1:8080 \\
        --policy_type=fdp --pretrained_name_or_path=outputs/train/fr3/checkpoints/last/pretrained_model \\
        --actions_per_chunk=8 --fps=10 --task="push the block"

Flags: LeRobot 0.6.1's ``RobotClientConfig`` plus ``--server_timeout_s``. LeRobot's ``RobotClient`` runs the
robot (its control loop and its action-receiver thread). Killed mid-episode, LeRobot's server leaves LeRobot's
client logging "Error sending observation" once a second forever; this client instead treats the server as
lost when

- a call to it fails (any ``grpc.RpcError``; the channel has no gRPC retries, so a dead server is seen at
  once, not after seconds of retried calls while queued actions keep going out; sending an observation has
  ``--server_timeout_s`` as its deadline, so a hung server fails it), or
- no action chunk has queued an action and no action was left to execute for ``--server_timeout_s``
  (a server that stopped answering, answers too slowly, or answers only with actions for timesteps already
  executed, which LeRobot's client drops; ``FIRST_CHUNK_TIMEOUT_S`` before the first chunk), or
- a chunk it sends is malformed: each received chunk is checked before any of it is queued, every action
  one value per action key of the robot (``robot.action_features``) and every value finite.

Then, under the lock every command is sent under: the queued actions are dropped and nothing more is sent
(the arm holds its last commanded position: nothing stale or extrapolated reaches it), the episode is marked
failed (``robot.guard.fail``: the FR3's joint-delta guard then refuses every later command), the client
stops and the process exits 1, at most ``--server_timeout_s`` plus a control period and the robot's
disconnect after the server stopped answering (a control period or two after a failed call). A server that
cannot be reached, or refuses the policy, at start-up exits 2 with its message; Ctrl-C exits 0 (arriving
while a command is sent, it lets that command finish and be counted first). The last
line logged is a summary: actions executed, their rate from the first command on against ``--fps``, the
delay to the first command (the server's first inference) and the time of the last command.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field

from lerobot_fdp.deploy.checks import start_async_command

PROGRAM = "lerobot-fdp-robot-client"
DEFAULT_SERVER_TIMEOUT_S = 2.0  # with --server_timeout_s unset: max(this, MIN_CONTROL_PERIODS control periods)
MIN_CONTROL_PERIODS = 3
# Until the first chunk arrives the bound is max(this, --server_timeout_s): the server's first inference
# includes its warm-up (1.7 s for the tests' tiny FDP on a loaded 2-core machine).
FIRST_CHUNK_TIMEOUT_S = 30.0
EXIT_EPISODE_FAILED, EXIT_NOT_STARTED = 1, 2

logger = logging.getLogger(PROGRAM)


def chunk_problem(actions, action_keys, robot_type: str, source: str = "the policy server") -> str | None:
    """What is wrong with a received chunk (a list of LeRobot ``TimedAction``), or None if every action has one
    finite value per key of ``action_keys`` (the robot's ``action_features``, which LeRobot maps them onto)."""
    import torch

    chunk = f"action chunk from {source}"
    keys = list(action_keys)
    takes = (f"the robot '{robot_type}' takes {len(keys)} "
             f"({', '.join(keys) if len(keys) <= 10 else ', '.join(keys[:4]) + ', ..., ' + keys[-1]})")
    values = []
    for i, timed in enumerate(actions):
        try:
            value = torch.as_tensor(timed.get_action())
        except Exception as e:  # noqa: BLE001  not a tensor, nor anything that makes one
            return f"{chunk}: action {i} is not numeric ({type(e).__name__}: {e})"
        values.append(value)
    shapes = [tuple(v.shape) for v in values]
    wrong = [i for i, shape in enumerate(shapes) if shape != (len(keys),)]
    if wrong:
        if len(wrong) == len(shapes) and len(set(shapes)) == 1 and len(shapes[0]) == 1:
            return f"{chunk} has {shapes[0][0]} values per action, {takes}"
        i = wrong[0]
        what = f"{shapes[i][0]} values" if len(shapes[i]) == 1 else f"shape {shapes[i]}"
        return (f"{chunk} has {what} at action {i} (timestep "
                f"{actions[i].get_timestep()}; {len(wrong)} of {len(shapes)} actions wrong), {takes}")
    for i, value in enumerate(values):
        if value.is_floating_point() or value.is_complex():
            bad = (~torch.isfinite(value)).nonzero().flatten().tolist()
            if bad:
                n_bad = sum(int((~torch.isfinite(v)).sum()) for v in values)
                return (f"{chunk} has non-finite values at action {i}, dim {', '.join(map(str, bad))} "
                        f"({', '.join(f'{keys[j]}={value[j].item()}' for j in bad)}; timestep "
                        f"{actions[i].get_timestep()}; {n_bad} of {len(values) * len(keys)} values in the chunk)")
    return None


def server_timeout(server_timeout_s: float | None, fps: float) -> float:
    """The watchdog's bound [s]; ValueError naming --server_timeout_s if it is under 3 control periods."""
    shortest = MIN_CONTROL_PERIODS / fps
    if server_timeout_s is None:
        return max(DEFAULT_SERVER_TIMEOUT_S, shortest)
    if not server_timeout_s >= shortest:
        raise ValueError(f"--server_timeout_s must be >= {MIN_CONTROL_PERIODS} control periods ({shortest:.3f} s at "
                         f"--fps={fps:g}), or unset for max({DEFAULT_SERVER_TIMEOUT_S:g} s, {MIN_CONTROL_PERIODS} "
                         f"periods); got {server_timeout_s}")
    return float(server_timeout_s)


def make_client_classes():
    """(config class, client class), built on LeRobot's (imported only after the version gate)."""
    import grpc
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient
    from lerobot.transport import services_pb2_grpc
    from lerobot.transport.utils import grpc_channel_options

    from lerobot_fdp.robots.safety import sigint_deferred

    @dataclass
    class WatchedRobotClientConfig(RobotClientConfig):
        # Seconds without an action chunk while no action is left to execute before the server counts as
        # lost (a failed call counts at once). Unset: max(2 s, 3 control periods); at least 3 periods.
        server_timeout_s: float | None = field(default=None, metadata={"help": "Watchdog bound in seconds"})

        def __post_init__(self):
            super().__post_init__()
            self.watchdog_s = server_timeout(self.server_timeout_s, self.fps)

    class _WatchedStub:
        """The client's stub, telling the client of every answer and every failed call."""

        def __init__(self, stub, client):
            self._stub, self._client = stub, client

        def _call(self, name, *args, **kwargs):
            try:
                answer = getattr(self._stub, name)(*args, **kwargs)
            except grpc.RpcError as e:
                self._client._rpc_failed(name, e)
                raise
            return answer

        def __getattr__(self, name):
            if name == "SendObservations":  # the control loop never waits longer than the watchdog
                return lambda *a, **k: self._call(name, *a, timeout=self._client.config.watchdog_s, **k)
            return lambda *a, **k: self._call(name, *a, **k)

    class WatchedRobotClient(RobotClient):
        """LeRobot's RobotClient; every command is sent under ``_command_lock`` unless the server is lost."""

        def __init__(self, config):
            super().__init__(config)  # connects the robot
            self.channel.close()  # LeRobot's channel retries calls to a dead server for seconds
            self.channel = grpc.insecure_channel(self.server_address, grpc_channel_options(enable_retries=False))
            self.stub = _WatchedStub(services_pb2_grpc.AsyncInferenceStub(self.channel), self)
            self._command_lock = threading.Lock()
            self.started = False
            self.start_error: str | None = None
            self.fault: str | None = None
            self.fault_at: float | None = None  # time.time() of the fault
            self.n_executed = 0
            self.n_chunks = 0  # chunks that queued at least one action
            self.n_stale_chunks = 0  # chunks received whose every action was for a timestep already executed
            self._stale_in_a_row = 0  # such chunks since the last that queued an action
            self.first_command_at: float | None = None
            self.last_command_at: float | None = None
            self._last_activity = time.monotonic()

        def start(self):
            ok = super().start()
            self.started = ok
            return ok

        def _rpc_failed(self, name, error):
            reason = f"{name} to the policy server at {self.server_address} failed: {error.code().name}: {error.details()}"
            if not self.started:
                self.start_error = reason
            elif self.running:  # not the CANCELLED calls of our own shutdown
                self.lose_server(reason)

        def _aggregate_action_queues(self, incoming_actions, aggregate_fn=None):
            """Where a received chunk enters the queue: check it first (a malformed one is a server fault,
            nothing of it queued); only a chunk that queues an action shows the server alive."""
            problem = chunk_problem(incoming_actions, self.robot.action_features, self.config.robot.type,
                                    f"the policy server at {self.server_address}")
            if problem is not None:
                self.lose_server(problem)  # nothing of it queued; the queue dropped; the robot holds
                return
            if self.fault is not None:
                return
            super()._aggregate_action_queues(incoming_actions, aggregate_fn)
            with self.action_queue_lock:
                # LeRobot's aggregation puts the chunk's actions for future timesteps into a new queue and drops
                # the others; Queue.put counts each (get_nowait, the control loop's pop, does not uncount it).
                queued = self.action_queue.unfinished_tasks
            if queued:
                self._last_activity = time.monotonic()
                self.n_chunks += 1
                self._stale_in_a_row = 0
            else:
                self.n_stale_chunks += 1
                self._stale_in_a_row += 1
                logger.debug("action chunk of %d actions queued none: every timestep was already executed",
                             len(incoming_actions))

        def lose_server(self, reason: str) -> None:
            """Hold the robot (nothing more is sent), fail the episode, stop the client."""
            with self._command_lock:
                if self.fault is not None or not self.running:
                    return
                self.fault, self.fault_at = reason, time.time()
                with self.action_queue_lock:
                    dropped = self.action_queue.qsize()
                    self.action_queue.queue.clear()
            logger.error("POLICY SERVER LOST: %s. Dropped %d queued actions; no command is sent from now on (the "
                         "robot holds its last commanded position); episode marked failed; stopping.", reason, dropped)
            guard = getattr(self.robot, "guard", None)
            if callable(getattr(guard, "fail", None)):
                guard.fail(f"policy server lost: {reason}")
            self.shutdown_event.set()
            self.channel.close()  # ends the calls in flight, so both loops return now

        def actions_available(self):
            return self.fault is None and super().actions_available()

        def control_loop_action(self, verbose: bool = False):
            # Sent and counted whole (Ctrl-C delivered after): n_executed is the robot's count of commands.
            with sigint_deferred(), self._command_lock:
                if self.fault is not None or not self.actions_available():
                    return None
                performed = super().control_loop_action(verbose)
                self.last_command_at = time.time()
                self.first_command_at = self.first_command_at or self.last_command_at
                self.n_executed += 1
                self._last_activity = time.monotonic()
            return performed

        def watch(self) -> None:
            """Until the client stops: lose the server once it has been silent for ``watchdog_s``."""
            poll = min(0.05, self.config.environment_dt / 2)
            self._last_activity = time.monotonic()
            while self.running:
                time.sleep(poll)
                bound = self.config.watchdog_s if self.n_chunks else max(self.config.watchdog_s, FIRST_CHUNK_TIMEOUT_S)
                with self.action_queue_lock:
                    idle = self.action_queue.empty()
                silent = time.monotonic() - self._last_activity
                if idle and silent > bound:
                    stale = (f"; {self._stale_in_a_row} chunks received since the last that queued an action held "
                             f"only actions for timesteps already executed" if self._stale_in_a_row else "")
                    self.lose_server(f"no action chunk from the policy server at {self.server_address} for "
                                     f"{silent:.2f} s and no action left (bound: {bound:g} s"
                                     f"{'' if self.n_chunks else ' before the first chunk'}; --server_timeout_s)"
                                     f"{stale}")

    return WatchedRobotClientConfig, WatchedRobotClient


def run(cfg, client_class) -> int:
    """Drive the robot as LeRobot's ``async_client`` does, with the watchdog; the exit status."""
    client = client_class(cfg)
    status = 0
    if not client.start():
        client.stop()
        logger.error("could not start: %s", client.start_error or "the policy server did not answer")
        return EXIT_NOT_STARTED
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    watchdog = threading.Thread(target=client.watch, daemon=True)
    receiver.start()
    watchdog.start()
    loop_started = time.time()
    try:
        client.control_loop(task=cfg.task)
    except KeyboardInterrupt:
        logger.info("stopped by the operator")
    except Exception as e:  # noqa: BLE001  the robot refused or failed (e.g. the FR3's SafetyStopError, RobotFaultError)
        logger.error("EPISODE FAILED: the robot raised %s: %s", type(e).__name__, e)
        status = EXIT_EPISODE_FAILED
    finally:
        loop_ended = time.time()
        client.stop()
        receiver.join(timeout=cfg.watchdog_s)
        watchdog.join(timeout=1.0)
    if client.fault is not None:
        status = EXIT_EPISODE_FAILED
    first, last = client.first_command_at, client.last_command_at
    span = loop_ended - first if first else 0.0  # from the first command to the end of the control loop
    rate = client.n_executed / span if span > 0 else 0.0
    logger.info("robot client summary: %d actions executed in %.2f s from the first command (%.2f actions/s at "
                "--fps=%d), first command %s s after the control loop started, last command at %s, fault at %s, "
                "exit %d%s", client.n_executed, span, rate, cfg.fps, f"{first - loop_started:.2f}" if first else "none",
                f"{last:.3f}" if last else "none", f"{client.fault_at:.3f}" if client.fault_at else "none", status,
                f"; episode failed: {client.fault}" if client.fault else "")
    return status


def main() -> None:
    start_async_command(PROGRAM)
    import draccus

    config_class, client_class = make_client_classes()
    try:
        cfg = draccus.parse(config_class=config_class)  # as LeRobot's draccus.wrap'ed async_client parses
    except draccus.utils.ParsingError as e:  # name what was wrong, not only "Couldn't instantiate class ..."
        raise SystemExit(f"{PROGRAM}: {e.__cause__ or e}") from None
    status = run(cfg, client_class)
    logger.info("robot client exits at %.3f, status %d", time.time(), status)
    # The robot is disconnected and the channel closed: exit now. Python's own teardown (torch, MuJoCo, gRPC)
    # takes 5 s on a loaded 2-core machine, longer than the bound this client keeps.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


if __name__ == "__main__":
    main()
