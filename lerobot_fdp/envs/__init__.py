"""Simulated env types for ``lerobot-eval`` (registered on import; no MuJoCo model is loaded here).

- ``--env.type=adroit``: Adroit Door/Hammer/Pen/Relocate (``lerobot_fdp.envs.adroit``).
- ``--env.type=fdp_metaworld``: the 50 Metaworld v3 tasks (``lerobot_fdp.envs.metaworld_env``).
- ``--env.shift=none|color|distractor|occlusion``: render-only visual shifts (``lerobot_fdp.envs.shifts``).

Importing it imports no simulator and sets no ``MUJOCO_GL``: the renderer is chosen when an env is built
(``lerobot_fdp.envs.mujoco_gl``).
"""

from lerobot_fdp.envs.configs import AdroitEnvConfig, FDPMetaworldEnvConfig

__all__ = ["AdroitEnvConfig", "FDPMetaworldEnvConfig"]
