"""lerobot-fdp: Factorized Diffusion Policies for LeRobot.

Importing this package registers the ``fdp`` policy config, the project's env types
(``adroit``, ``fdp_metaworld``), the ``fr3`` robot and its teleoperators with LeRobot's registries, and
makes ``LeRobotDataset``'s delta-timestamp queries decode only the column they ask for
(:mod:`lerobot_fdp.datasets.delta_query`) and a resumed ``lerobot-train`` continue the uninterrupted
run's data order (:mod:`lerobot_fdp.datasets.resume_epoch`).
"""

from lerobot_fdp import envs, robots, teleoperators  # noqa: F401  (registration side effects)
from lerobot_fdp.datasets import install_delta_query, install_resume_epoch
from lerobot_fdp.policy import FDPConfig

install_delta_query()
install_resume_epoch()

__all__ = ["FDPConfig"]
