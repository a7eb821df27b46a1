"""The MuJoCo OpenGL backend of the project's env types, chosen where they build MuJoCo.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported. Offscreen rendering of the policy
cameras (``lerobot_fdp.envs.rendering``) is much faster with EGL on a headless Linux host
(docs/lerobot-fixes.md, "The MuJoCo renderer"), so the
modules that build the project's envs call :func:`choose_mujoco_gl` before they import MuJoCo
(``rendering``, ``FDPSimEnvConfig.create_envs``, ``lerobot-fdp-record``); ``import lerobot_fdp`` never
does. A value the user set is kept. On Linux it is EGL where ``libEGL.so.1`` loads, else OSMesa (software
rendering, no display needed) where ``libOSMesa`` loads; nothing is set off Linux (MuJoCo's own default:
CGL on macOS, GLFW elsewhere), on a Linux host that loads neither, or once MuJoCo is imported (it would
have no effect).

``./demo.sh`` and ``./test.sh`` run this file as a script, ``python -P lerobot_fdp/envs/mujoco_gl.py``,
which prints the backend to export (an empty line: MuJoCo's default) without importing the package.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys

logger = logging.getLogger(__name__)

EGL_LIBRARIES = ("libEGL.so.1",)
OSMESA_LIBRARIES = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")  # libosmesa6 (Debian), mesa-libOSMesa


def _loads(names: tuple[str, ...]) -> bool:
    """Whether one of the shared libraries ``names`` loads."""
    for name in names:
        try:
            ctypes.CDLL(name)
        except OSError:
            continue
        return True
    return False


def host_backend() -> str | None:
    """The backend this host renders offscreen with: ``egl`` on Linux where libEGL loads, else ``osmesa``
    where libOSMesa loads; None (MuJoCo's default) off Linux or where neither loads."""
    if not sys.platform.startswith("linux"):
        return None
    if _loads(EGL_LIBRARIES):
        return "egl"
    if _loads(OSMESA_LIBRARIES):
        logger.info("libEGL.so.1 does not load: MuJoCo renders with OSMesa, in software (set MUJOCO_GL to choose).")
        return "osmesa"
    logger.info(
        "Neither libEGL.so.1 nor libOSMesa loads: MuJoCo renders with its default backend, GLFW, which needs a "
        "display (install libegl1 or libosmesa6, or set MUJOCO_GL to choose)."
    )
    return None


def choose_mujoco_gl() -> str | None:
    """Set ``MUJOCO_GL`` for this process (and the processes it starts) to :func:`host_backend` when MuJoCo
    is not imported yet and the user set no backend. Returns the backend in effect
    (``os.environ["MUJOCO_GL"]``), None for MuJoCo's default."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen is not None or "mujoco" in sys.modules:
        return chosen
    backend = host_backend()
    if backend is not None:
        os.environ["MUJOCO_GL"] = backend
    return backend


if __name__ == "__main__":  # the backend for ./demo.sh and ./test.sh to export ('' for MuJoCo's default)
    print(choose_mujoco_gl() or "")
