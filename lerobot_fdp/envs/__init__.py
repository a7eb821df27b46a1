"""Simulated env types for ``lerobot-eval`` (registered on import; no MuJoCo model is loaded here).

- ``--env.type=adroit``: Adroit Door/Hammer/Pen/Relocate (``lerobot_fdp.envs.adroit``).
- ``--env.type=fdp_metaworld``: the 50 Metaworld v3 tasks (``lerobot_fdp.envs.metaworld_env``).
- ``--env.shift=none|color|distractor|occlusion``: render-only visual shifts (``lerobot_fdp.envs.shifts``).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering, before mujoco is imported

from lerobot_fdp.envs.configs import AdroitEnvConfig, FDPMetaworldEnvConfig  # noqa: E402

__all__ = ["AdroitEnvConfig", "FDPMetaworldEnvConfig"]
