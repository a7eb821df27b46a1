"""Fast offscreen cameras for policy observations.

``FastCameraRenderer(model, height, width)`` renders ``(H, W, 3) uint8`` frames from named cameras with
shadows, reflections, skybox, haze and multisampling off (a fraction of the cost of MuJoCo's default
rendering; timings in docs/evaluation.md). A camera is either a camera of the
MJCF model (given by its name) or a free camera (``FreeCamera``: lookat, distance, azimuth, elevation),
so new viewpoints never change the model. ``scene_hook(scene)`` runs between ``update_scene`` and
``render``; visual shifts use it to recolour geoms or add distractor geoms to the *scene* only.
"""

from __future__ import annotations

import atexit
import weakref
from collections.abc import Callable
from dataclasses import dataclass

from lerobot_fdp.envs.mujoco_gl import choose_mujoco_gl

choose_mujoco_gl()  # EGL on a headless Linux host, unless the user chose: before mujoco is imported

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

_FAST_OFF_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_HAZE")


@dataclass(frozen=True)
class FreeCamera:
    """A viewpoint that is not part of the model: looks at ``lookat`` from ``distance`` metres."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def to_mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance = self.distance
        cam.azimuth = self.azimuth
        cam.elevation = self.elevation
        return cam


CameraSpec = str | FreeCamera  # a model camera name, or a free camera
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    """Free GL contexts before interpreter teardown (avoids noisy EGL errors at exit)."""
    for renderer in list(_LIVE):
        renderer.close()


class FastCameraRenderer:
    """Renders ``{camera_name: (H, W, 3) uint8}`` from a shared ``MjModel``/``MjData`` pair.

    The renderer is created lazily on the first call (so building an env, e.g. in the parent process of
    an async vector env, costs no GL context). Only ``model.vis.quality.offsamples`` (a visual setting)
    is changed on the model; physics is untouched.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, cameras: dict[str, CameraSpec]):
        self.model = model
        self.height = int(height)
        self.width = int(width)
        self.cameras = dict(cameras)
        self._renderer: mujoco.Renderer | None = None
        _LIVE.add(self)
        self._mjv_cams = {
            name: (spec.to_mjv() if isinstance(spec, FreeCamera) else spec) for name, spec in self.cameras.items()
        }

    def _ensure(self) -> mujoco.Renderer:
        if self._renderer is None:
            self.model.vis.quality.offsamples = 0  # no multisampling
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.width)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.height)
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            for flag in _FAST_OFF_FLAGS:
                self._renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        return self._renderer

    def render(
        self, data: mujoco.MjData, camera: str, scene_hook: Callable[[mujoco.MjvScene, str], None] | None = None
    ) -> np.ndarray:
        """One frame ``(H, W, 3) uint8`` from ``camera`` (a key of ``self.cameras``)."""
        renderer = self._ensure()
        renderer.update_scene(data, self._mjv_cams[camera])
        if scene_hook is not None:
            scene_hook(renderer.scene, camera)
        return renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.close()
            except Exception:  # noqa: BLE001  (EGL teardown errors at exit are harmless)
                pass
            self._renderer = None
