"""The MuJoCo OpenGL backend of the project's env types, chosen where they build MuJoCo.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported. Offscreen rendering of the policy
cameras is ~15x faster with EGL on a headless Linux host (``lerobot_fdp.envs.rendering``), so the
modules that build the project's envs call :func:`choose_mujoco_gl` before they import MuJoCo
(``rendering``, ``FDPSimEnvConfig.create_envs``, ``lerobot-fdp-record``); ``import lerobot_fdp`` never
does. A value the user set is kept, and nothing is set off Linux (MuJoCo's own default: CGL on macOS,
GLFW elsewhere), where libEGL cannot be loaded, or once MuJoCo is imported (it would have no effect).
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys

logger = logging.getLogger(__name__)


def choose_mujoco_gl() -> str | None:
    """Set ``MUJOCO_GL=egl`` for this process (and the processes it starts) when MuJoCo is not imported
    yet, the user set no backend, the host is Linux and ``libEGL.so.1`` loads. Returns the backend in
    effect (``os.environ["MUJOCO_GL"]``), None for MuJoCo's default."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen is not None or "mujoco" in sys.modules or not sys.platform.startswith("linux"):
        return chosen
    try:
        ctypes.CDLL("libEGL.so.1")
    except OSError:
        logger.info("libEGL.so.1 does not load: MuJoCo renders with its default backend (set MUJOCO_GL to choose).")
        return None
    os.environ["MUJOCO_GL"] = "egl"
    return "egl"
