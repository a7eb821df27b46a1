"""Visual distribution shifts for evaluation (render-only, seeded).

Every shift changes only what a camera sees, never the simulation: colours and distractors are edited
in the ``MjvScene`` after ``update_scene`` (the ``MjModel`` is not touched), occlusion edits the
rendered image. ``qpos``/``qvel`` trajectories are identical with and without a shift.

- ``none``: no change.
- ``color``: the table and every non-robot object get a random colour per episode; ``severity`` in
  [0, 1] blends from the original colour (0) to the random one (1).
- ``distractor``: ``round(3 * severity)`` (at least 1) random boxes/spheres/cylinders drawn on the
  table at random positions and colours per episode (visual only: no collisions).
- ``occlusion``: the camera is blocked intermittently during the rollout. At each step an occlusion
  event starts with probability ``0.1 * severity`` (when none is active) and lasts 5-15 steps; during
  an event the frame is blanked (black) or a random-colour rectangle covering ``min(0.9, 0.4 +
  0.3 * severity)`` of each side is pasted over it. Each camera has its own events.
- ``blackout``: the camera stops delivering images for one long stretch per episode, as an unplugged
  or failed camera does: from a random step in [0, 50) it returns all-black frames for
  ``max(1, round(100 * severity))`` steps (each camera its own stretch). Occlusion is short and
  frequent; blackout is one failure long enough to last many action chunks.

Seeding: ``reset(seed)`` with the episode seed makes the shift reproducible; ``reset(None)`` continues
the shift's own random stream.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_fdp.envs.specs import SHIFTS, check_choice

_SHIFT_SEED_OFFSET = 7_919  # decorrelates the shift's stream from the env's own seeding


@dataclass(frozen=True)
class SceneInfo:
    """What a shift needs to know about a scene.

    ``object_geoms``: ids of geoms to recolour (table + non-robot objects).
    ``table_region``: ``(low_xyz, high_xyz)`` of a box on the table where distractors may appear.
    """

    object_geoms: tuple[int, ...]
    table_region: tuple[tuple[float, float, float], tuple[float, float, float]]


def non_robot_geoms(model: mujoco.MjModel) -> tuple[int, ...]:
    """Visible geoms whose kinematic tree has no actuated joint (table, door, objects, ...)."""
    robot_roots = set()
    for act in range(model.nu):
        if model.actuator_trntype[act] == mujoco.mjtTrn.mjTRN_JOINT:
            robot_roots.add(int(model.body_rootid[model.jnt_bodyid[model.actuator_trnid[act, 0]]]))
    geoms = []
    for g in range(model.ngeom):
        if model.geom_rgba[g, 3] == 0 and model.geom_matid[g] < 0:
            continue
        if int(model.body_rootid[model.geom_bodyid[g]]) in robot_roots:
            continue
        if model.geom_bodyid[g] == 0 and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue  # the floor stays; it is barely visible from policy cameras
        geoms.append(g)
    return tuple(geoms)


class VisualShift:
    """Base class: a shift with its own random stream; subclasses override the hooks."""

    name = "none"

    def __init__(self, severity: float, scene: SceneInfo):
        if severity < 0:
            raise ValueError(f"shift_severity must be >= 0, got {severity}")
        self.severity = float(severity)
        self.scene = scene
        self.rng = np.random.default_rng(_SHIFT_SEED_OFFSET)

    def reset(self, seed: int | None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng([_SHIFT_SEED_OFFSET, int(seed)])
        self._on_reset()

    def _on_reset(self) -> None:
        pass

    def step(self) -> None:
        """Called once per env step (before the observation is rendered)."""

    def edit_scene(self, scene: mujoco.MjvScene, camera: str) -> None:
        """Edit the scene between ``update_scene`` and ``render``."""

    def edit_image(self, image: np.ndarray, camera: str) -> np.ndarray:
        """Edit a rendered ``(H, W, 3) uint8`` frame."""
        return image


class ColorShift(VisualShift):
    name = "color"

    def _on_reset(self) -> None:
        n = len(self.scene.object_geoms)
        self._colors = dict(zip(self.scene.object_geoms, self.rng.uniform(0.0, 1.0, size=(n, 3)), strict=True))

    def edit_scene(self, scene: mujoco.MjvScene, camera: str) -> None:
        alpha = min(1.0, self.severity)
        for i in range(scene.ngeom):
            geom = scene.geoms[i]
            if geom.objtype != mujoco.mjtObj.mjOBJ_GEOM:
                continue
            color = self._colors.get(int(geom.objid))
            if color is not None:
                geom.rgba[:3] = (1 - alpha) * geom.rgba[:3] + alpha * color
                geom.matid = -1  # drop textures so the new colour shows


class DistractorShift(VisualShift):
    name = "distractor"
    _TYPES = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER)

    def _on_reset(self) -> None:
        n = max(1, round(3 * self.severity))
        low, high = (np.asarray(v, dtype=np.float64) for v in self.scene.table_region)
        self._items = []
        for _ in range(n):
            size = self.rng.uniform(0.02, 0.045)
            pos = self.rng.uniform(low, high)
            pos[2] = low[2] + size
            kind = self._TYPES[int(self.rng.integers(len(self._TYPES)))]
            rgba = np.append(self.rng.uniform(0.0, 1.0, 3), 1.0)
            self._items.append((kind, np.array([size, size, size]), pos, rgba))

    def edit_scene(self, scene: mujoco.MjvScene, camera: str) -> None:
        for kind, size, pos, rgba in self._items:
            if scene.ngeom >= scene.maxgeom:
                return
            mujoco.mjv_initGeom(
                scene.geoms[scene.ngeom], kind, size, pos, np.eye(3).ravel(), rgba.astype(np.float32)
            )
            scene.ngeom += 1


class OcclusionShift(VisualShift):
    name = "occlusion"

    def _on_reset(self) -> None:
        self._episode_seed = int(self.rng.integers(2**31))
        self._t = 0
        self._cams: dict[str, dict] = {}  # camera -> {"rng", "t", "event"}

    def step(self) -> None:
        self._t += 1

    def _advance(self, camera: str, shape: tuple[int, int]) -> dict | None:
        """Event schedule of one camera, a function of (episode seed, camera, step) only."""
        state = self._cams.get(camera)
        if state is None:
            cam_key = zlib.crc32(camera.encode())
            state = {"rng": np.random.default_rng([self._episode_seed, cam_key]), "t": -1, "event": None}
            self._cams[camera] = state
        rng = state["rng"]
        while state["t"] < self._t:
            state["t"] += 1
            event = state["event"]
            if event is not None:
                event["left"] -= 1
                if event["left"] <= 0:
                    state["event"] = event = None
            if event is None and rng.uniform() < 0.1 * self.severity:
                h, w = shape
                frac = min(0.9, 0.4 + 0.3 * self.severity)
                bh, bw = max(1, int(frac * h)), max(1, int(frac * w))
                state["event"] = {
                    "left": int(rng.integers(5, 16)),
                    "blank": bool(rng.uniform() < 0.5),
                    "y": int(rng.integers(0, h - bh + 1)),
                    "x": int(rng.integers(0, w - bw + 1)),
                    "h": bh,
                    "w": bw,
                    "rgb": rng.integers(0, 256, 3).astype(np.uint8),
                }
        return state["event"]

    def edit_image(self, image: np.ndarray, camera: str) -> np.ndarray:
        event = self._advance(camera, image.shape[:2])
        if event is None:
            return image
        out = image.copy()
        if event["blank"]:
            out[:] = 0
        else:
            out[event["y"] : event["y"] + event["h"], event["x"] : event["x"] + event["w"]] = event["rgb"]
        return out


class BlackoutShift(VisualShift):
    name = "blackout"

    def _on_reset(self) -> None:
        self._episode_seed = int(self.rng.integers(2**31))
        self._t = 0
        self._stretch: dict[str, range] = {}  # camera -> the steps it is black

    def step(self) -> None:
        self._t += 1

    def blacked_out(self, camera: str) -> bool:
        """Whether ``camera`` delivers nothing at the current step (a function of episode seed, camera, step)."""
        stretch = self._stretch.get(camera)
        if stretch is None:
            rng = np.random.default_rng([self._episode_seed, zlib.crc32(camera.encode())])
            start = int(rng.integers(0, 50))
            stretch = self._stretch[camera] = range(start, start + max(1, round(100 * self.severity)))
        return self._t in stretch

    def edit_image(self, image: np.ndarray, camera: str) -> np.ndarray:
        return np.zeros_like(image) if self.blacked_out(camera) else image


_SHIFT_CLASSES = {cls.name: cls for cls in (VisualShift, ColorShift, DistractorShift, OcclusionShift, BlackoutShift)}


def check_shift(name: str) -> str:
    return check_choice("shift", name, SHIFTS)


def make_shift(name: str, severity: float, scene: SceneInfo) -> VisualShift:
    """Build the shift called ``name`` (one of ``SHIFTS``)."""
    return _SHIFT_CLASSES[check_shift(name)](severity, scene)
