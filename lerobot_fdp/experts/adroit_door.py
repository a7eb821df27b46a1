"""Scripted Adroit Door expert (privileged state + arm IK).

Phases: reach above the handle bar, descend onto it, wrap the fingers, twist the latch (the palm
pose follows the handle as the latch turns about its axis), pull the door open (the palm pose follows
the handle as the door turns about its hinge). Variety per episode: grasp offset along the bar,
phase speeds, and small action noise (the closed loop recovers from it).
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_fdp.experts.base import JointTargetActions, hand_posture, smoothstep
from lerobot_fdp.experts.ik import SiteIK

ARM_JOINTS = ["ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0"]


class DoorExpert:
    def __init__(self, noise: float = 0.02):
        self.noise = noise

    def reset(self, env, rng: np.random.Generator) -> None:
        m = env.model
        self.rng = rng
        self.ik = SiteIK(m, "S_grasp", ARM_JOINTS)
        self.to_action = JointTargetActions(m)
        self.stiffness = np.array([self.to_action.stiffness(j) for j in ARM_JOINTS])
        self.handle_body = int(m.site_bodyid[m.site("S_handle").id])
        self.latch_q = m.jnt_qposadr[m.joint("latch").id]
        self.hinge_q = m.jnt_qposadr[m.joint("door_hinge").id]
        self.offset = np.array([rng.uniform(-0.07, -0.03), rng.uniform(-0.005, 0.02), rng.uniform(0.02, 0.03)])
        self.speed = rng.uniform(0.8, 1.25)
        self.latch_goal = rng.uniform(1.5, 1.7)
        self.sag = np.zeros(3)  # integral correction for gravity sag / servo lag
        self.t = 0
        self.phase = "reach"
        self.phase_t = 0
        self.q_arm = env.data.qpos[self.ik.qadr].copy()
        _, self.palm_mat = self.ik.site_pose(env.data.qpos)
        self.rel = None

    def _handle_pose(self, qpos: np.ndarray, latch: float | None = None, hinge: float | None = None):
        scratch = self.ik.scratch
        scratch.qpos[:] = qpos
        if latch is not None:
            scratch.qpos[self.latch_q] = latch
        if hinge is not None:
            scratch.qpos[self.hinge_q] = hinge
        mujoco.mj_kinematics(self.ik.model, scratch)
        return scratch.xpos[self.handle_body].copy(), scratch.xmat[self.handle_body].reshape(3, 3).copy()

    def _next_phase(self, name: str) -> None:
        self.phase, self.phase_t = name, 0

    def act(self, env) -> np.ndarray:
        d = env.data
        qpos = d.qpos.copy()
        handle = d.site_xpos[env.inner.handle_site_id].copy()
        palm = d.site_xpos[env.inner.grasp_site_id].copy()
        closure = 0.0
        dur = lambda n: max(1, int(n / self.speed))  # noqa: E731
        if self.phase == "reach":
            target_pos, target_mat = handle + self.offset + np.array([0, 0, 0.05]), self.palm_mat
            if np.linalg.norm(palm - target_pos) < 0.02 or self.phase_t > dur(80):
                self._next_phase("descend")
        elif self.phase == "descend":
            target_pos, target_mat = handle + self.offset, self.palm_mat
            if np.linalg.norm(palm - target_pos) < 0.01 or self.phase_t > dur(40):
                self._next_phase("wrap")
        elif self.phase == "wrap":
            target_pos, target_mat = handle + self.offset, self.palm_mat
            closure = smoothstep(self.phase_t / dur(25))
            if self.phase_t > dur(30):
                hpos, hmat = self._handle_pose(qpos)
                pos, mat = self.ik.site_pose(np.concatenate([qpos[:0], qpos]))
                pos = handle + self.offset
                self.rel = (hmat.T @ (pos - hpos), hmat.T @ self.palm_mat)
                self.latch0 = qpos[self.latch_q]
                self._next_phase("twist")
        if self.phase in ("twist", "pull"):
            closure = 1.0
            if self.phase == "twist":
                s = smoothstep(self.phase_t / dur(50))
                latch, hinge = self.latch0 + s * (self.latch_goal - self.latch0), 0.0
                if self.phase_t > dur(60):
                    self._next_phase("pull")
            else:
                s = smoothstep(self.phase_t / dur(120))
                latch, hinge = self.latch_goal, 1.57 * s
            hpos, hmat = self._handle_pose(qpos, latch, hinge)
            target_pos, target_mat = hpos + hmat @ self.rel[0], hmat @ self.rel[1]
        self.q_arm = self.ik.solve(qpos, target_pos, target_mat)
        sag = self.ik.gravity_torque(qpos, self.q_arm) / self.stiffness  # feed-forward gravity comp.
        targets = dict(zip(ARM_JOINTS, self.q_arm + sag, strict=True))
        targets.update(hand_posture(closure))
        self.t += 1
        self.phase_t += 1
        action = self.to_action(targets)
        if self.noise > 0:
            action = np.clip(action + self.rng.normal(0, self.noise, action.shape), -1, 1).astype(np.float32)
        return action
