"""Robots for LeRobot's record/rollout tools (registered on import).

Importing registers ``--robot.type=fr3``; neither the Franka client library nor mujoco is imported here.
"""

from lerobot_fdp.robots.fr3 import FR3, FR3Config
from lerobot_fdp.robots.safety import JointDeltaGuard, RobotFaultError, SafetyGuardedRobot, SafetyStopError

__all__ = ["FR3", "FR3Config", "JointDeltaGuard", "RobotFaultError", "SafetyGuardedRobot", "SafetyStopError"]
