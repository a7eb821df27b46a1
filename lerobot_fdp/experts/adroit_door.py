"""Scripted Adroit Door expert (privileged state + arm IK).

Geometry (gymnasium-robotics ``adroit_door.xml``): the handle is a bar along the latch body's x
axis, ``0.15`` m in front of the latch axis (world +y, parallel to the forearm roll joint ``ARRz``);
turning the latch by ``+theta`` swings the bar's free end down. The door unlatches for
``theta > ~1.1`` rad and then swings about its vertical hinge towards the robot.

Phases: reach above a point of the bar (palm down, fingers along +y, i.e. across the bar), descend
until the palm presses on the bar, wrap the fingers, twist (the palm pose is the grasp pose rotated
about the latch axis by a commanded angle that leads the measured latch angle, so the palm and
fingers push the bar round until the latch passes ``unlatch`` rad), then pull (the grasp pose is
rotated about the hinge axis, again leading the measured hinge angle; orientation follows only
partly, within the wrist's yaw range). Commands lead the measured state, so the controller keeps
pushing until the mechanism actually moves (the latch has 5 N m of friction).

Variety per episode: grasp point along the bar, grasp depth, phase speeds, lead angles, how far
the latch is turned before pulling, and Gaussian action noise (the closed loop recovers from it).
"""

from __future__ import annotations

import os
import mujoco
import numpy as np

from lerobot_fdp.experts.base import JointTargetActions, hand_posture, smoothstep
from lerobot_fdp.experts.ik import SiteIK, axis_rotation

ARM_JOINTS = ["ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0"]


class DoorExpert:
    def __init__(self, noise: float = 0.02):
        self.noise = noise

    def reset(self, env, rng: np.random.Generator) -> None:
        m = env.model
        self.rng = rng
        self.ik = SiteIK(m, "S_grasp", ARM_JOINTS, rot_weight=0.5)
        self.to_action = JointTargetActions(m)
        self.stiffness = np.array([self.to_action.stiffness(j) for j in ARM_JOINTS])
        self.latch_body = m.body("latch").id
        self.latch_jnt = m.joint("latch").id
        self.hinge_jnt = m.joint("door_hinge").id
        self.latch_q = m.jnt_qposadr[self.latch_jnt]
        self.hinge_q = m.jnt_qposadr[self.hinge_jnt]
        # grasp point in the latch frame: along the bar (x), bar at y=-0.15; z: palm presses down
        self.grasp_local = np.array([rng.uniform(0.08, 0.13), -0.15 + rng.uniform(-0.01, 0.01),
                                     rng.uniform(-0.025, -0.012)])
        self.speed = rng.uniform(0.8, 1.25)
        self.twist_lead = rng.uniform(0.35, 0.55)
        self.pull_lead = rng.uniform(0.3, 0.5)
        self.unlatch = rng.uniform(1.3, 1.45)
        self.orient_follow = rng.uniform(-0.5, -0.3)  # share of the hinge rotation the palm follows
        self.max_roll = 1.9
        self.pull_roll = rng.uniform(1.1, 1.3)
        self.release_at = float(os.environ.get("REL", 0.85))
        self.retreat = np.array([float(os.environ.get("RX", -0.05)), -0.12, -0.08])
        self.pull_rate = float(os.environ.get("RATE", 0.03))
        self.pull_lead = float(os.environ.get("LEAD", 0.5))
        self.transit_speed = rng.uniform(0.012, 0.02)
        self.push_at = rng.uniform(0.36, 0.44)  # along the leaf from the hinge
        self.push_depth = rng.uniform(0.02, 0.04)
        self.push_dz = rng.uniform(-0.05, 0.03)
        self.phase, self.phase_t = "reach", 0
        _, self.palm_mat = self.ik.site_pose(env.data.qpos)  # palm down, fingers along +y
        self.twist_cmd = 0.0
        self.pull_cmd = 0.0

    # -- geometry ---------------------------------------------------------------------------------
    def _grasp_pose(self, d, twist: float, pull: float) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the grasp target with the latch at ``twist`` and the door at ``pull``."""
        m = self.ik.model
        s = self.ik.scratch
        s.qpos[:] = d.qpos
        s.qpos[self.latch_q] = 0.0
        s.qpos[self.hinge_q] = 0.0
        mujoco.mj_kinematics(m, s)
        lpos, lmat = s.xpos[self.latch_body].copy(), s.xmat[self.latch_body].reshape(3, 3).copy()
        hinge_pos = s.xanchor[self.hinge_jnt].copy()
        hinge_axis = s.xaxis[self.hinge_jnt].copy()
        latch_axis = s.xaxis[self.latch_jnt].copy()
        rl = axis_rotation(latch_axis, twist)
        pos = lpos + rl @ (lmat @ self.grasp_local)
        mat = axis_rotation(latch_axis, min(twist, self.max_roll)) @ self.palm_mat
        rh = axis_rotation(hinge_axis, pull)
        pos = hinge_pos + rh @ (pos - hinge_pos)
        mat = axis_rotation(hinge_axis, self.orient_follow * pull) @ mat
        return pos, mat

    def _leaf_frame(self, d, hinge: float):
        """Hinge point, leaf direction ``u`` (hinge -> free edge) and front normal ``n`` at ``hinge``."""
        h = d.xanchor[self.hinge_jnt].copy()
        u = np.array([-np.cos(hinge), -np.sin(hinge), 0.0])
        n = np.array([np.sin(hinge), -np.cos(hinge), 0.0])
        h[2] = d.xpos[self.latch_body][2]
        return h, u, n

    def _push_mat(self, hinge: float) -> np.ndarray:
        """Palm rolled a quarter turn (back of the hand facing the leaf's back face), yawed with it."""
        roll = axis_rotation(np.array([0.0, 1.0, 0.0]), np.pi / 2)
        return axis_rotation(np.array([0.0, 0.0, 1.0]), hinge - np.pi / 2) @ roll @ self.palm_mat

    def _leaf_coords(self, d, hinge: float, pos: np.ndarray) -> np.ndarray:
        h, u, n = self._leaf_frame(d, hinge)
        rel = pos - h
        return np.array([rel @ u, rel @ n, rel[2]])

    def _from_leaf(self, d, hinge: float, s: float, o: float, z: float) -> np.ndarray:
        h, u, n = self._leaf_frame(d, hinge)
        return h + s * u + o * n + np.array([0.0, 0.0, z])

    def _push_target(self, d, palm, hinge):
        """Slide off the handle, go round the door's free edge, push its back face (back of the hand)."""
        if self.phase == "around":
            if self.waypoints is None:
                s0, o0, z0 = self._leaf_coords(d, hinge, palm)
                self.grasp_mat = d.site_xmat[self.ik.site].reshape(3, 3).copy()
                self.waypoints = [(s0, o0 + 0.05, z0 - 0.13), (0.7, 0.14, z0 - 0.1), (0.7, -0.14, self.push_dz),
                                  (self.push_at, -0.15, self.push_dz)]
                self.push_cmd = hinge
                self.wp_i = 0
            goal = self._from_leaf(d, hinge, *self.waypoints[self.wp_i])
            step = goal - palm
            dist = np.linalg.norm(step)
            target = palm + step * min(1.0, 2 * self.transit_speed / max(dist, 1e-6))
            mat = self.grasp_mat if self.wp_i == 0 else self._push_mat(hinge)
            if dist < 0.035 or self.phase_t > 50:
                self.wp_i += 1
                self.phase_t = 0
                if self.wp_i == len(self.waypoints):
                    self._next_phase("push")
            return target, mat, 0.0
        self.push_cmd = min(max(self.push_cmd, hinge) + 0.02 * self.speed, hinge + self.pull_lead, 1.65)
        target = self._from_leaf(d, self.push_cmd, self.push_at, -(0.05 + 0.06 - self.push_depth), self.push_dz)
        return target, self._push_mat(self.push_cmd), 0.0

    def _next_phase(self, name: str) -> None:
        self.phase, self.phase_t = name, 0

    def act(self, env) -> np.ndarray:
        d = env.data
        latch, hinge = float(d.qpos[self.latch_q]), float(d.qpos[self.hinge_q])
        palm = d.site_xpos[env.inner.grasp_site_id]
        dur = lambda n: max(1, int(n / self.speed))  # noqa: E731
        closure = 0.0
        if self.phase == "reach":
            target_pos, target_mat = self._grasp_pose(d, 0.0, 0.0)
            target_pos = target_pos + np.array([0.0, 0.0, 0.07])
            if np.linalg.norm(palm - target_pos) < 0.02 or self.phase_t > dur(90):
                self._next_phase("descend")
        elif self.phase == "descend":
            target_pos, target_mat = self._grasp_pose(d, 0.0, 0.0)
            if np.linalg.norm(palm - target_pos) < 0.015 or self.phase_t > dur(40):
                self._next_phase("wrap")
        elif self.phase == "wrap":
            target_pos, target_mat = self._grasp_pose(d, 0.0, 0.0)
            closure = smoothstep(self.phase_t / dur(20))
            if self.phase_t > dur(25):
                self.twist_cmd = latch
                self._next_phase("twist")
        else:
            closure = 1.0
            if self.phase == "twist":
                self.twist_cmd = min(self.twist_cmd + 0.03 * self.speed, latch + self.twist_lead, 1.9)
                if latch > self.unlatch or self.phase_t > dur(150):
                    self.pull_cmd = hinge
                    self.max_roll = self.pull_roll
                    self.ik.rot_weight = 0.2
                    self._next_phase("pull")
            elif self.phase == "pull":
                self.pull_cmd = min(self.pull_cmd + self.pull_rate, hinge + self.pull_lead, 1.65)
                if hinge > self.release_at or self.phase_t > dur(150):
                    self._next_phase("release")
                    self.release_pos = palm.copy()
                    self.release_mat = d.site_xmat[self.ik.site].reshape(3, 3).copy()
            if self.phase == "release":
                closure = 0.0
                s = smoothstep(self.phase_t / 30)
                _, _, n = self._leaf_frame(d, hinge)
                target_pos = self.release_pos + s * np.array([0.0, 0.0, -0.15]) + smoothstep(self.phase_t / 60 - 0.5) * 0.1 * n
                target_mat = self.release_mat
            else:
                target_pos, target_mat = self._grasp_pose(d, self.twist_cmd, self.pull_cmd)
        q_arm = self.ik.solve(d.qpos, target_pos, target_mat)
        sag = self.ik.gravity_torque(d.qpos, q_arm) / self.stiffness  # feed-forward gravity comp.
        targets = dict(zip(ARM_JOINTS, q_arm + sag, strict=True))
        targets.update(hand_posture(closure))
        self.phase_t += 1
        action = self.to_action(targets)
        if self.noise > 0:
            action = np.clip(action + self.rng.normal(0, self.noise, action.shape), -1, 1).astype(np.float32)
        return action

    def debug(self, env) -> str:
        d = env.data
        return f"latch={d.qpos[self.latch_q]:.2f} hinge={d.qpos[self.hinge_q]:.2f} tw={self.twist_cmd:.2f} pl={self.pull_cmd:.2f} wp={getattr(self, "wp_i", -1)}"
