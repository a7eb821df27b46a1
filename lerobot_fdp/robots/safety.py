"""Joint-delta safety stop (FDP paper, real-robot "Robot Safety Check").

Before every joint command: ``||j_target - j_current||_2 <= threshold`` (default 0.1 rad), targets finite
and inside the FR3 joint limits. On the first violation nothing is sent, the robot is stopped, the episode
is marked failed (reason and per-joint delta logged) and every later command is refused until ``reset()``.

``JointDeltaGuard`` is the check itself; ``SafetyGuardedRobot`` wraps the ``send_action`` of any LeRobot
``Robot`` with it. ``sigint_deferred`` makes a command (check, send, count) whole against Ctrl-C.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

logger = logging.getLogger("lerobot_fdp.safety")

# Franka Research 3 joint position limits [rad], from Franka's published FR3 "Limits for Franka Research 3"
# (https://frankarobotics.github.io/docs/control_parameters.html#limits-for-franka-research-3).
FR3_JOINT_LOWER = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_JOINT_UPPER = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
DEFAULT_THRESHOLD_RAD = 0.1


class sigint_deferred:  # a context manager, used as a statement
    """``with sigint_deferred():`` a SIGINT (Ctrl-C) arriving inside the block is delivered when it ends; a
    second one inside the block is delivered at once (the operator insists: a hung command can still be
    interrupted, at the price of the counts below).

    A command is then checked, sent and counted whole or not at all: a KeyboardInterrupt cannot fall between
    the guard accepting a target and the robot sending it (or between sending and counting), so the guard's
    "commands accepted" and the robot's "commands sent" agree by construction. Only in the main thread
    (where Python runs signal handlers) and only under a handler set from Python; elsewhere a no-op. Nests.
    """

    def __enter__(self):
        self._previous = None
        if threading.current_thread() is not threading.main_thread():
            return self
        previous = signal.getsignal(signal.SIGINT)
        if previous is None:  # a handler not installed from Python: leave it alone
            return self
        self._pending = 0

        def defer(signum, frame):
            self._pending += 1
            if self._pending > 1:  # a second Ctrl-C: hand both to the handler now
                signal.signal(signal.SIGINT, previous)
                self._previous, pending, self._pending = None, self._pending, 0
                for _ in range(pending):
                    signal.raise_signal(signal.SIGINT)

        signal.signal(signal.SIGINT, defer)
        self._previous = previous
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            for _ in range(self._pending):  # to the handler they were meant for, now (each: a second Ctrl-C
                signal.raise_signal(signal.SIGINT)  # may mean "force"); the first KeyboardInterrupt ends it
        return False


class SafetyStopError(RuntimeError):
    """Raised when the guard refuses a command; ``delta`` is ``j_target - j_current`` (or None)."""

    def __init__(self, reason: str, delta: np.ndarray | None = None):
        super().__init__(reason)
        self.reason = reason
        self.delta = delta


class RobotFaultError(RuntimeError):
    """Raised when the robot itself fails mid-episode: the connection to it is lost, or it aborts a motion
    (a reflex: communication constraints, a limit it enforces). The episode is marked failed and no further
    command is sent until the episode is reset."""


class JointDeltaGuard:
    """Latching joint-command check.

    Args:
        threshold: max allowed ``||target - current||_2`` in rad.
        lower, upper: (n_joints,) joint limits; default FR3.
        on_stop: called once when the guard trips (e.g. ``backend.stop``).
    """

    def __init__(
        self,
        threshold: float = DEFAULT_THRESHOLD_RAD,
        lower: Sequence[float] | None = FR3_JOINT_LOWER,
        upper: Sequence[float] | None = FR3_JOINT_UPPER,
        on_stop: Callable[[], None] | None = None,
    ):
        if not threshold > 0:
            raise ValueError(f"threshold must be > 0, got {threshold}")
        self.threshold = float(threshold)
        self.lower = None if lower is None else np.asarray(lower, dtype=float)
        self.upper = None if upper is None else np.asarray(upper, dtype=float)
        self.on_stop = on_stop
        self.reset()

    def reset(self) -> None:
        """Re-arm for a new episode."""
        self.tripped = False
        self.episode_failed = False
        self.failure_reason: str | None = None
        self.failure_delta: np.ndarray | None = None
        self.n_accepted = 0
        logger.info("safety guard armed (threshold=%.3f rad)", self.threshold)

    def check(self, target: Sequence[float], current: Sequence[float]) -> np.ndarray:
        """Return ``target`` as a float array (n,) if it may be sent; else trip and raise SafetyStopError."""
        if self.tripped:
            logger.warning("safety guard: command refused, guard tripped earlier (%s)", self.failure_reason)
            raise SafetyStopError(f"guard tripped earlier: {self.failure_reason}", self.failure_delta)
        target = np.asarray(target, dtype=float).reshape(-1)
        current = np.asarray(current, dtype=float).reshape(-1)
        if target.shape != current.shape:
            self._trip(f"target shape {target.shape} != current shape {current.shape}", None)
        if not np.all(np.isfinite(target)):
            self._trip(f"non-finite target {np.array2string(target, precision=4)}", None)
        if not np.all(np.isfinite(current)):
            self._trip(f"non-finite current joint state {np.array2string(current, precision=4)}", None)
        if self.lower is not None and self.upper is not None:
            outside = np.flatnonzero((target < self.lower) | (target > self.upper))
            if outside.size:
                joints = ", ".join(
                    f"joint_{i + 1}={target[i]:.4f} not in [{self.lower[i]:.4f}, {self.upper[i]:.4f}]"
                    for i in outside
                )
                self._trip(f"target outside FR3 joint limits: {joints}", target - current)
        delta = target - current
        norm = float(np.linalg.norm(delta))
        if norm > self.threshold:
            self._trip(
                f"||j_target - j_current||_2 = {norm:.4f} rad > threshold {self.threshold:.4f}; "
                f"delta = {np.array2string(delta, precision=4)}",
                delta,
            )
        self.n_accepted += 1
        logger.debug("safety guard: command accepted (||delta||=%.4f rad)", norm)
        return target

    def fail(self, reason: str) -> None:
        """Latch a failure found outside the check (e.g. a robot fault): like a trip, without stopping or
        raising; every later command is refused until ``reset()``."""
        if not self.tripped:
            self.tripped = True
            self.episode_failed = True
            self.failure_reason = reason
            self.failure_delta = None

    def _trip(self, reason: str, delta: np.ndarray | None) -> None:
        self.tripped = True
        self.episode_failed = True
        self.failure_reason = reason
        self.failure_delta = delta
        logger.error("SAFETY STOP: nothing sent, robot stopped, episode marked failed: %s", reason)
        if self.on_stop is not None:
            try:
                self.on_stop()
            except Exception:  # the stop must never mask the refusal
                logger.exception("safety guard: stopping the robot raised")
        raise SafetyStopError(reason, delta)


class SafetyGuardedRobot:
    """Wrap any LeRobot ``Robot`` so ``send_action`` passes the guard first.

    Args:
        robot: a connected-or-not LeRobot robot.
        joint_keys: action keys holding joint positions (same keys are read from ``get_observation()``).
        guard: a JointDeltaGuard; ``on_stop`` defaults to ``robot.stop()`` when the robot has one.
        read_joints: optional ``() -> (n,)`` current joints (defaults to reading ``get_observation()``).
    Every other attribute is forwarded to the wrapped robot.
    """

    def __init__(
        self,
        robot: Any,
        joint_keys: Sequence[str],
        guard: JointDeltaGuard | None = None,
        read_joints: Callable[[], np.ndarray] | None = None,
    ):
        self.robot = robot
        self.joint_keys = list(joint_keys)
        self.guard = guard if guard is not None else JointDeltaGuard()
        if self.guard.on_stop is None and callable(getattr(robot, "stop", None)):
            self.guard.on_stop = robot.stop
        self._read_joints = read_joints or self._joints_from_observation

    def _joints_from_observation(self) -> np.ndarray:
        obs = self.robot.get_observation()
        return np.array([float(obs[k]) for k in self.joint_keys])

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        target = [action.get(k, np.nan) for k in self.joint_keys]
        self.guard.check(target, self._read_joints())
        return self.robot.send_action(action)

    def reset_safety(self) -> None:
        self.guard.reset()

    @property
    def episode_failed(self) -> bool:
        return self.guard.episode_failed

    def __getattr__(self, name: str) -> Any:
        return getattr(self.robot, name)
