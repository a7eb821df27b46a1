"""lerobot-fdp: Factorized Diffusion Policies for LeRobot.

Importing this package registers the ``fdp`` policy config, the project's env types
(``adroit``, ``fdp_metaworld``), the ``fr3`` robot and its teleoperators with LeRobot's registries, and
nothing else: it sets no environment variable of its own (the LeRobot modules it imports set those every
LeRobot CLI has set before it imports plugins: ``docs/lerobot-fixes.md``), no RNG state and none of
LeRobot's code, so a user training another policy with the plugin installed sees LeRobot unchanged.
The two data-path fixes (:mod:`lerobot_fdp.datasets`) are installed when an ``FDPConfig`` is constructed, i.e. for FDP runs;
the wrapper that hands ``lerobot-eval``'s episode seeds to an FDP policy (:mod:`lerobot_fdp.policy.rollout_seeds`)
when an ``FDPPolicy`` is built in a process running LeRobot's eval;
the MuJoCo renderer is chosen where the project's env types build MuJoCo (``docs/lerobot-fixes.md``).
"""

from lerobot_fdp import envs, robots, teleoperators  # noqa: F401  (registration side effects)
from lerobot_fdp.policy import FDPConfig

__all__ = ["FDPConfig"]
