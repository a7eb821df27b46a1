"""Scripted Adroit Relocate expert: pick the ball up and carry it to the target (privileged state + arm IK).

The palm site ``S_grasp`` is driven by IK over all arm joints (slides ``ARTx/ARTy/ARTz``, rotations
``ARRx/ARRy/ARRz`` and the wrist ``WRJ1/WRJ0``; the slides alone cannot lower the palm to the ball)
with the palm kept at its initial, palm-down orientation, plus a feed-forward gravity term (the
arm's position servos sag under load).

Phases: ``reach`` above the ball, ``descend`` onto it (``S_grasp`` ~2 cm behind the ball's centre and
2-3.5 cm below it: the palm presses the ball onto the table), ``close`` the fingers to a fixed power
grasp with the palm held still, ``carry`` (lift, then move so that the *ball* tracks the target, using
the measured ball-in-hand offset), ``hold`` at the target. A drop sends it back to ``reach``.
Success (ball within 0.1 m of the target) ends the episode in the recorder. The remaining failures
(their rate: BENCHMARKS.md, "Scripted experts"): the ball slowly slips out of the back of the hand on
long carries and the regrasp runs out of time.

Variety per episode: grasp offset, hover height, phase speeds, lift height, Gaussian action noise.
"""

from __future__ import annotations

import numpy as np

from lerobot_fdp.experts.base import JointTargetActions, hand_posture, smoothstep, with_action_noise
from lerobot_fdp.experts.ik import SiteIK

ARM_JOINTS = ["ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0"]


class RelocateExpert:
    def __init__(self, noise: float = 0.02):
        self.noise = noise

    def reset(self, env, rng: np.random.Generator) -> None:
        m = env.model
        self.rng = rng
        self.ik = SiteIK(m, "S_grasp", ARM_JOINTS, rot_weight=0.3)
        self.to_action = JointTargetActions(m)
        self.stiffness = np.array([self.to_action.stiffness(j) for j in ARM_JOINTS])
        self.obj_body = env.inner.obj_body_id
        self.target_site = env.inner.target_obj_site_id
        self.palm_site = env.inner.S_grasp_site_id
        _, self.palm_mat = self.ik.site_pose(env.data.qpos)  # keep the initial palm-down orientation
        # S_grasp - ball at the grasp (tuned by sweeps: higher or further forward drops the ball)
        self.grasp_offset = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.026, -0.014),
                                      rng.uniform(-0.035, -0.02)])
        self.hover = rng.uniform(0.08, 0.12)
        self.speed = rng.uniform(0.8, 1.25)
        self.lift = rng.uniform(0.06, 0.1)
        self.grip = 1.0  # finger closure of the grasp (1.2-1.4 squeezes harder but drops more often)
        self.phase, self.phase_t = "reach", 0
        self.start = env.data.site_xpos[self.palm_site].copy()

    # -- helpers ----------------------------------------------------------------------------------
    def _dur(self, n: float) -> int:
        return max(1, int(n / self.speed))

    def _next(self, name: str) -> None:
        self.phase, self.phase_t = name, 0

    def _ball(self, d) -> np.ndarray:
        return d.xpos[self.obj_body].copy()

    def _dropped(self, in_hand: np.ndarray, palm: np.ndarray) -> bool:
        if np.linalg.norm(in_hand) <= 0.09:
            return False
        self.start = palm.copy()
        self._next("reach")
        return True

    # -- phases: each returns (palm target, finger closure) ---------------------------------------
    def _reach(self, d, palm):
        goal = self._ball(d) + self.grasp_offset + np.array([0.0, 0.0, self.hover])
        s = smoothstep(self.phase_t / self._dur(60))
        if s >= 1 and (np.linalg.norm(palm - goal) < 0.02 or self.phase_t > self._dur(100)):
            self._next("descend")
        return self.start + s * (goal - self.start), 0.0

    def _descend(self, d, palm):
        ball = self._ball(d)
        s = smoothstep(self.phase_t / self._dur(30))
        goal = ball + self.grasp_offset + np.array([0.0, 0.0, (1 - s) * self.hover])
        if s >= 1 and (np.linalg.norm(palm - goal) < 0.015 or self.phase_t > self._dur(50)):
            self.grasp_goal = goal  # held still while the fingers close (do not chase the ball)
            self._next("close")
        return goal, 0.0

    def _close(self, d, palm):
        goal = self.grasp_goal
        closure = self.grip * smoothstep(self.phase_t / self._dur(25))
        if self.phase_t > self._dur(35):
            self.lift_from = palm.copy()
            self.carry_steps = 60 + 300 * np.linalg.norm(d.site_xpos[self.target_site] - palm)
            self._next("carry")
        return goal, closure

    def _carry(self, d, palm):
        target = d.site_xpos[self.target_site]
        in_hand = palm - self._ball(d)  # measured ball-in-hand offset
        if self._dropped(in_hand, palm):
            return palm, 0.0
        goal = target + in_hand
        lift = smoothstep(self.phase_t / self._dur(30)) * np.array([0.0, 0.0, self.lift])
        s = smoothstep((self.phase_t - self._dur(15)) / self._dur(self.carry_steps))
        if s >= 1:
            self._next("hold")
        return self.lift_from + lift + s * (goal - self.lift_from - lift), self.grip

    def _hold(self, d, palm):
        in_hand = palm - self._ball(d)
        if self._dropped(in_hand, palm):
            return palm, 0.0
        return d.site_xpos[self.target_site] + in_hand, self.grip

    # -- interface --------------------------------------------------------------------------------
    def act(self, env) -> np.ndarray:
        d = env.data
        palm = d.site_xpos[self.palm_site].copy()
        goal, closure = getattr(self, f"_{self.phase}")(d, palm)
        q_arm = self.ik.solve(d.qpos, goal, self.palm_mat)
        sag = self.ik.gravity_torque(d.qpos, q_arm) / self.stiffness
        targets = dict(zip(ARM_JOINTS, q_arm + sag, strict=True))
        targets.update(hand_posture(closure))
        self.phase_t += 1
        return with_action_noise(self.to_action(targets), self.rng, self.noise)

    def debug(self, env) -> str:
        d = env.data
        ball, target = self._ball(d), d.site_xpos[self.target_site]
        return f"phase={self.phase} ball_z={ball[2]:.3f} dist={np.linalg.norm(ball - target):.3f}"
