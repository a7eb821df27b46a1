"""Scripted PushT expert (LeRobot's ``--env.type=pusht``): an analytic quasi-static pushing controller, no
simulation in the loop. It reads the block's pose (privileged state); the policies it teaches see the
camera and the agent's position only.

The T block (gym-pusht) is quasi-static: it moves only while the disc agent (radius 15) pushes it.
Every control step the expert re-plans from the block's pose error ``E = (dx, dy, L * dtheta)`` of its
centre of gravity (angle scaled by ``L`` px/rad, wrapped to [-pi, pi]); the goal pose, the centre of
gravity and the block's inertia are read from the env at ``reset``:

- Candidate pushes are points on the T's outline (every few px on each edge, away from the concave
  corners the disc cannot reach) pushed along the edge's inward normal ``d``. A push at lever arm ``r``
  from the CoG moves the block along ``u = (d, L * (r x d) / I)`` (the rigid-body impulse response per
  unit mass, ``I`` the block's moment over its mass): through the CoG it translates, near the bar's ends it mostly rotates.
- The best push maximises the progress ``u . E / |u|`` (the rate the error shrinks), minus a small cost
  for the detour to reach it; the current push is kept while it stays nearly as good (hysteresis).
- Approach: the agent goes to a pre-push point ``MARGIN`` px outside the edge, straight when that path
  clears the block, otherwise around it along a circle of radius ``ORBIT`` about the CoG.
- Push: the agent is driven through the contact point by the step that removes the predicted error
  (``J = u . E / |u|^2``), capped at ``MAX_PUSH`` px a step, so it converges to within ~2 px and ~2 degrees.

Its success rate within LeRobot's 300 steps and criterion (coverage > 95%) is in docs/datasets-and-envs.md
(``python -m benchmarks.experiments.experts_success --env pusht --task PushT-v0``).
"""

from __future__ import annotations

import numpy as np
import shapely.geometry as sg

AGENT_R = 15.0
OUTLINE = np.array([(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], float)
CONCAVE = {3, 6}  # outline vertices at the stem's root: the disc cannot reach within AGENT_R of them
L = 55.0  # px per rad in the pose error (~ the block's radius of gyration)
ORBIT = 95.0  # radius of the detour circle about the CoG (the T reaches 75 px from its CoG)
MARGIN = 6.0  # clearance of the pre-push point beyond contact
MAX_PUSH = 30.0  # the most the agent is driven past contact in one control step (px)
APPROACH_STEP = 40.0  # the farthest target ahead of the agent on a straight approach (px)
LO, HI = 20.0, 492.0  # where the agent may be sent (walls at 5 and 506)


def rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


def cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def contact_candidates(step: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Points (K, 2) on the T's outline and their outward normals (K, 2), in the block's frame."""
    points, normals = [], []
    for i, a in enumerate(OUTLINE):
        b = OUTLINE[(i + 1) % len(OUTLINE)]
        length = np.linalg.norm(b - a)
        t0 = (AGENT_R + 3 if i in CONCAVE else 3) / length
        t1 = 1 - (AGENT_R + 3 if (i + 1) % len(OUTLINE) in CONCAVE else 3) / length
        n = np.array([b[1] - a[1], a[0] - b[0]]) / length  # the outline is counter-clockwise
        for t in np.linspace(t0, t1, max(2, int((t1 - t0) * length / step) + 1)):
            points.append(a + t * (b - a))
            normals.append(n)
    return np.array(points), np.array(normals)


class PushTExpert:
    """``keep``: the current push is kept while its score is at least ``keep`` x the best one's;
    ``detour_cost``: score lost per px from the agent to a push's pre-push point (x |E|)."""

    def __init__(self, keep: float = 0.8, detour_cost: float = 0.002):
        self.keep, self.detour_cost = keep, detour_cost
        self.points, self.normals = contact_candidates()

    def reset(self, env, rng: np.random.Generator) -> None:
        """Read the episode's goal and the block's mass properties; forget the current push. The expert is
        deterministic, so ``rng`` is unused."""
        self.cog_local = np.array(env.block.center_of_gravity)  # in the block's frame
        self.inertia = env.block.moment / env.block.mass
        self.goal = np.array(env.goal_pose, dtype=float)  # body-origin pose (x, y, angle)
        self.goal_cog = self.goal[:2] + rot(self.goal[2]) @ self.cog_local
        self.choice: int | None = None
        self.pushing = False

    def _pose(self, env):
        """Block CoG (2,), rotation (2, 2), pose error E (3,) and the block outline (shapely)."""
        angle = float(env.block.angle)
        R = rot(angle)
        origin = np.array(env.block.position)
        cog = origin + R @ self.cog_local
        error = np.array([*(self.goal_cog - cog), L * wrap(self.goal[2] - angle)])
        outline = sg.Polygon(origin + OUTLINE @ R.T)
        return cog, R, error, outline

    def _scores(self, cog, R, error, agent):
        """Score (K,) of every candidate push, its motion u (K, 3), world contact point (K, 2) and normal (K, 2)."""
        p = self.points @ R.T + (cog - R @ self.cog_local)  # world contact points
        n = self.normals @ R.T
        d = -n
        r = p - cog
        u = np.column_stack([d, L * (r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0]) / self.inertia])
        progress = u @ error / np.linalg.norm(u, axis=1)
        pre = p + n * (AGENT_R + MARGIN)
        reachable = np.all((pre > LO) & (pre < HI), axis=1)
        score = progress - self.detour_cost * np.linalg.norm(error) * np.linalg.norm(pre - agent, axis=1)
        return np.where(reachable, score, -np.inf), u, p, n

    def act(self, env) -> np.ndarray:
        """Next agent target (2,): re-plan the push, then approach its pre-push point or push."""
        agent = np.array(env.agent.position)
        cog, R, error, outline = self._pose(env)
        score, u, p, n = self._scores(cog, R, error, agent)
        best = int(np.argmax(score))
        if self.choice is None or score[self.choice] < self.keep * score[best]:
            if self.choice is None or np.linalg.norm(self.points[best] - self.points[self.choice]) > 8:
                self.pushing = False
            self.choice = best
        k = self.choice
        touch = p[k] + n[k] * AGENT_R  # agent centre at contact
        if not self.pushing:
            pre = touch + n[k] * MARGIN
            if np.linalg.norm(agent - pre) < 3:
                self.pushing = True
            else:
                return self._approach(agent, pre, cog, outline)
        J = max(0.0, u[k] @ error / (u[k] @ u[k]))
        r = p[k] - cog
        advance = J * (1 + cross(r, -n[k]) ** 2 / self.inertia)
        target = touch - n[k] * min(advance, MAX_PUSH)
        return np.clip(target, LO, HI).astype(np.float32)

    def _approach(self, agent, pre, cog, outline) -> np.ndarray:
        """Next target towards ``pre``: straight if that clears the block, else around it on the orbit."""
        if sg.LineString([agent, pre]).distance(outline) > AGENT_R:
            step = pre - agent
            dist = np.linalg.norm(step)
            target = agent + step * min(1.0, APPROACH_STEP / dist)
        else:
            a, b = agent - cog, pre - cog
            phi = np.arctan2(a[1], a[0])
            turn = np.clip(wrap(np.arctan2(b[1], b[0]) - phi), -0.6, 0.6)
            target = cog + ORBIT * np.array([np.cos(phi + turn), np.sin(phi + turn)])
        return np.clip(target, LO, HI).astype(np.float32)
