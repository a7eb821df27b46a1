"""Discovery shim: LeRobot imports the module named like this distribution (``lerobot_policy_fdp``).

Importing it registers the ``fdp`` policy, the project's env types and the ``fr3`` robot.
"""

import lerobot_fdp  # noqa: F401
