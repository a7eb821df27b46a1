"""Shared pieces of the scripted experts.

An expert has ``reset(env, rng)`` (called after ``env.reset``) and ``act(env) -> action``; it may read
privileged simulator state (``env.model``/``env.data``), the policy never does.
"""

from __future__ import annotations

import mujoco
import numpy as np


class JointTargetActions:
    """Maps absolute joint targets to Adroit's normalised actions in [-1, 1] (``(nu,)``).

    Adroit's position servos have force ``gain * ctrl + bias1 * q``: they settle at
    ``q = gain * ctrl / -bias1`` (2.5 x ctrl for the arm, 1 x ctrl for wrist and fingers).
    """

    def __init__(self, model: mujoco.MjModel):
        self.nu = model.nu
        self.index = {model.joint(int(model.actuator_trnid[a, 0])).name: a for a in range(model.nu)}
        ctrl = model.actuator_ctrlrange
        self.mean = ctrl.mean(axis=1)
        self.half_range = 0.5 * (ctrl[:, 1] - ctrl[:, 0])
        self.model_bias1 = model.actuator_biasprm[:, 1].copy()
        self.ctrl_per_q = -model.actuator_biasprm[:, 1] / model.actuator_gainprm[:, 0]

    def stiffness(self, joint: str) -> float:
        """Servo stiffness ``-bias1`` (N m / rad) of ``joint``: a torque ``tau`` sags it by ``tau / k``."""
        a = self.index[joint]
        return -float(self.model_bias1[a])

    def __call__(self, targets: dict[str, float]) -> np.ndarray:
        ctrl = self.mean.copy()
        for joint, value in targets.items():
            a = self.index[joint]
            ctrl[a] = value * self.ctrl_per_q[a]
        return np.clip((ctrl - self.mean) / self.half_range, -1.0, 1.0).astype(np.float32)


def hand_posture(closure: float, thumb: float | None = None) -> dict[str, float]:
    """Finger joint targets: ``closure`` 0 (open) .. 1 (fist-like power grasp)."""
    thumb = closure if thumb is None else thumb
    targets = {}
    for f in ("FF", "MF", "RF"):
        targets.update({f"{f}J3": 0.0, f"{f}J2": 1.1 * closure, f"{f}J1": 1.3 * closure, f"{f}J0": 1.0 * closure})
    targets.update({"LFJ4": 0.0, "LFJ3": 0.0, "LFJ2": 1.1 * closure, "LFJ1": 1.3 * closure, "LFJ0": 1.0 * closure})
    targets.update({"THJ4": 0.8 * thumb, "THJ3": 1.1 * thumb, "THJ2": 0.15 * thumb, "THJ1": 0.4 * thumb,
                    "THJ0": 0.6 * thumb})
    return targets


def smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3 - 2 * x)


def with_action_noise(action: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    """Gaussian exploration noise on a [-1, 1] action (A,), clipped back into range; none if std == 0."""
    if std <= 0:
        return action
    return np.clip(action + rng.normal(0, std, action.shape), -1, 1).astype(np.float32)
