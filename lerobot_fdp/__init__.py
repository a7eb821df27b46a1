"""lerobot-fdp: Factorized Diffusion Policies for LeRobot.

Importing this package registers the ``fdp`` policy config, the project's env types
(``adroit``, ``fdp_metaworld``), the ``fr3`` robot and its teleoperators with LeRobot's registries.
"""

from lerobot_fdp import envs, robots, teleoperators  # noqa: F401  (registration side effects)
from lerobot_fdp.policy import FDPConfig

__all__ = ["FDPConfig"]
