"""Scripted Adroit Door expert (privileged state + IK over all six arm joints, ``ARTz`` included).

Geometry (gymnasium-robotics ``adroit_door.xml``): the handle is a bar along the latch body's x
axis, 0.15 m in front of the latch axis (world +y); turning the latch by ``+theta`` swings the bar's
free end down and unlatches the door for ``theta > ~1.1``. The door swings about its vertical hinge
towards the robot; success is hinge >= 1.35 rad.

Why not pull the handle all the way: at hinge 1.35 the bar is ~0.05 m past the hinge in x
(0.35-0.45 m), beyond what the grasp site can reach (x <= ~0.38 m in any arm configuration).
So the door is flung by the handle to ~0.7 rad (it coasts to ~0.9-1.1), the hand opens, slides
back off the bar along its fingers, goes round the door's free edge and pushes the leaf's back
face with the back of the hand (facing the palm to it would need ARRz past its -1 rad limit).

Phases: reach (above the bar, palm down) -> descend -> wrap fingers -> twist (grasp pose rotated
about the latch axis, leading the measured latch angle) -> pull (grasp pose rotated about the
hinge axis, leading the measured hinge angle) -> leave (open, back off, waypoints in the door's
frame at the measured hinge angle) -> push (hand on the back face at the measured angle + a lead).
In free space (leave, push) the arm servos get a feed-forward stiffness boost, as they lag badly.

Variety per episode: grasp point on the bar, phase speeds, leads, release angle, push point, and
Gaussian action noise (the closed loop on the measured latch/hinge angles recovers from it).
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_fdp.experts.base import JointTargetActions, hand_posture, smoothstep, with_action_noise
from lerobot_fdp.experts.ik import SiteIK, axis_rotation

ARM_JOINTS = ["ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0"]


def palm_frame(normal: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """Palm body rotation (3, 3) with the palm facing ``normal`` and the fingers along ``fingers``."""
    y = -normal / np.linalg.norm(normal)  # the palm body's +y is the back of the hand
    z = fingers - (fingers @ y) * y
    z /= np.linalg.norm(z)
    return np.column_stack([np.cross(y, z), y, z])


class DoorExpert:
    def __init__(self, noise: float = 0.02, boost: float = 1.0, damp: float = 0.1):
        self.noise, self.boost, self.damp = noise, boost, damp

    # -- setup ------------------------------------------------------------------------------------
    def reset(self, env, rng: np.random.Generator) -> None:
        m, d = env.model, env.data
        self.rng = rng
        self.ik = SiteIK(m, "S_grasp", ARM_JOINTS, rot_weight=0.3)
        self.to_action = JointTargetActions(m)
        self.stiffness = np.array([self.to_action.stiffness(j) for j in ARM_JOINTS])
        self.latch_q = m.jnt_qposadr[m.joint("latch").id]
        self.hinge_q = m.jnt_qposadr[m.joint("door_hinge").id]
        self._door_geometry(m, d)
        palm = m.body("palm").id
        s = self.ik.scratch
        self.site_in_palm = s.xmat[palm].reshape(3, 3).T @ s.site_xmat[self.ik.site].reshape(3, 3)
        u = rng.uniform
        self.grasp_local = np.array([u(0.08, 0.13), -0.15 + u(-0.008, 0.008), u(-0.024, -0.014)])
        self.speed = u(0.85, 1.2)
        self.twist_lead, self.unlatch = u(0.45, 0.6), u(1.25, 1.4)
        self.pull_rate, self.pull_lead, self.release_at = u(0.03, 0.04), u(0.5, 0.6), u(0.6, 0.75)
        self.push_u, self.push_z, self.push_lead = u(0.3, 0.4), u(-0.14, -0.09), u(0.2, 0.3)
        self.twist_cmd = self.pull_cmd = 0.0
        self.cmd = d.site_xpos[self.ik.site].copy()  # the moving position target ("carrot")
        self.phase, self.phase_t, self.waypoint = "reach", 0, 0

    def _door_geometry(self, m, d) -> None:
        """Latch / hinge frames with the door closed (they are fixed for the episode)."""
        s = self.ik.scratch
        s.qpos[:] = d.qpos
        s.qpos[self.latch_q] = s.qpos[self.hinge_q] = 0.0
        mujoco.mj_kinematics(m, s)
        latch, hinge = m.joint("latch").id, m.joint("door_hinge").id
        b = m.body("latch").id
        self.latch_pos, self.latch_mat = s.xpos[b].copy(), s.xmat[b].reshape(3, 3).copy()
        self.latch_axis, self.hinge_axis = s.xaxis[latch].copy(), s.xaxis[hinge].copy()
        self.hinge_pos = s.xanchor[hinge].copy()
        s.qpos[:] = d.qpos
        mujoco.mj_kinematics(m, s)
        self.palm_mat0 = s.xmat[m.body("palm").id].reshape(3, 3).copy()  # palm down, fingers +y

    # -- geometry ---------------------------------------------------------------------------------
    def _door_point(self, u: float, n: float, dz: float, angle: float) -> np.ndarray:
        """World point ``u`` along the leaf from the hinge, ``n`` in front of it, ``dz`` above the latch."""
        closed = np.array([-u, -n, 0.0])
        p = self.hinge_pos + axis_rotation(self.hinge_axis, angle) @ closed
        p[2] = self.latch_pos[2] + dz
        return p

    def _push_mat(self, angle: float) -> np.ndarray:
        """Back of the hand flat on the leaf's back face, fingers towards the hinge.

        (Facing the palm to the leaf would need the forearm rolled past its -1 rad limit.)"""
        r = axis_rotation(self.hinge_axis, angle)
        return palm_frame(r @ np.array([0.0, 1.0, 0.0]), r @ np.array([1.0, 0.0, 0.0]))

    def _grasp_pose(self, twist: float, pull: float) -> tuple[np.ndarray, np.ndarray]:
        """Grasp target with the latch turned by ``twist`` and the door opened by ``pull``."""
        rl, rh = axis_rotation(self.latch_axis, twist), axis_rotation(self.hinge_axis, pull)
        pos = self.latch_pos + rl @ (self.latch_mat @ self.grasp_local)
        pos = self.hinge_pos + rh @ (pos - self.hinge_pos)
        return pos, rh @ rl @ self.palm_mat0

    def _next(self, name: str) -> None:
        self.phase, self.phase_t = name, 0

    def _dur(self, n: float) -> int:
        return max(1, int(n / self.speed))

    # -- phases: each returns (position goal, palm rotation, finger closure) -----------------------
    def _reach(self, latch, hinge, palm):
        pos, mat = self._grasp_pose(0.0, 0.0)
        pos = pos + np.array([0.0, 0.0, 0.07])
        if np.linalg.norm(palm - pos) < 0.03 or self.phase_t > self._dur(60):
            self._next("descend")
        return pos, mat, 0.0

    def _descend(self, latch, hinge, palm):
        pos, mat = self._grasp_pose(0.0, 0.0)
        if np.linalg.norm(palm - pos) < 0.015 or self.phase_t > self._dur(30):
            self._next("wrap")
        return pos, mat, 0.0

    def _wrap(self, latch, hinge, palm):
        pos, mat = self._grasp_pose(0.0, 0.0)
        if self.phase_t > self._dur(18):
            self.twist_cmd = latch
            self._next("twist")
        return pos, mat, smoothstep(self.phase_t / self._dur(15))

    def _twist(self, latch, hinge, palm):
        self.twist_cmd = min(self.twist_cmd + 0.04 * self.speed, latch + self.twist_lead, 1.75)
        if latch > self.unlatch or self.phase_t > self._dur(120):
            self.pull_cmd = hinge
            self._next("pull")
        pos, mat = self._grasp_pose(self.twist_cmd, 0.0)
        return pos, mat, 1.0

    def _pull(self, latch, hinge, palm):
        self.pull_cmd = min(self.pull_cmd + self.pull_rate * self.speed, hinge + self.pull_lead, 1.2)
        if hinge > self.release_at or self.phase_t > self._dur(110):
            self._next("leave")
        pos, mat = self._grasp_pose(self.twist_cmd, self.pull_cmd)
        return pos, mat, 1.0

    def _leave(self, latch, hinge, palm):
        """Open the hand, slide it back off the bar along the forearm, go round the free edge."""
        grasp_pos, grasp_mat = self._grasp_pose(self.twist_cmd, hinge)
        if self.waypoint == 0:  # open the fingers in place
            if self.phase_t > 6:
                self.waypoint, self.phase_t = 1, 0
            return grasp_pos, grasp_mat, 0.0
        if self.waypoint == 1:  # the bar lies beside the open palm: back off along the fingers
            pos, mat = grasp_pos - 0.15 * (grasp_mat @ np.array([0.0, 0.0, 1.0])), grasp_mat
        else:
            u, n = [(0.82, 0.26), (0.82, -0.22), (self.push_u, -0.22)][self.waypoint - 2]
            pos, mat = self._door_point(u, n, self.push_z, hinge), self._push_mat(hinge)
        if np.linalg.norm(palm - pos) < 0.06 or self.phase_t > self._dur(32):
            self.waypoint, self.phase_t = self.waypoint + 1, 0
            if self.waypoint == 5:
                self._next("push")
        return pos, mat, 0.0

    def _push(self, latch, hinge, palm):
        angle = min(hinge + self.push_lead, 1.57)
        return self._door_point(self.push_u, -0.09, self.push_z, angle), self._push_mat(angle), 0.0

    # -- control ----------------------------------------------------------------------------------
    def act(self, env) -> np.ndarray:
        d = env.data
        latch, hinge = float(d.qpos[self.latch_q]), float(d.qpos[self.hinge_q])
        palm = d.site_xpos[self.ik.site]
        goal, palm_mat, closure = getattr(self, "_" + self.phase)(latch, hinge, palm)
        step = goal - self.cmd  # move the target at a bounded speed
        max_step = 0.012 * self.speed
        self.cmd = self.cmd + step * min(1.0, max_step / (np.linalg.norm(step) + 1e-9))
        q_arm = self.ik.solve(d.qpos, self.cmd, palm_mat @ self.site_in_palm)
        sag = self.ik.gravity_torque(d.qpos, q_arm) / self.stiffness  # feed-forward gravity comp.
        q_now, qd_now = d.qpos[self.ik.qadr], d.qvel[self.ik.dadr]
        boost = self.boost * (q_arm - q_now) - self.damp * qd_now  # stiffer servo in free space
        boost *= self.phase in ("leave", "push")
        targets = dict(zip(ARM_JOINTS, q_arm + sag + boost, strict=True))
        targets.update(hand_posture(closure))
        self.phase_t += 1
        return with_action_noise(self.to_action(targets), self.rng, self.noise)

    def debug(self, env) -> str:
        """One line of mechanism state, for tuning scripts."""
        q = env.data.qpos
        return f"phase={self.phase} latch={q[self.latch_q]:.2f} hinge={q[self.hinge_q]:.2f}"
