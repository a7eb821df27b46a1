"""Teleoperators that drive the FR3 (``--teleop.type=fr3_spacemouse`` / ``fr3_keyboard``), registered on import.

Importing is cheap: neither pyspacemouse, pynput nor mujoco is imported until ``connect()``.
LeRobot builds the device from its config through ``make_device_from_device_class`` (config class name
minus ``Config``, looked up in this package), so the device classes are exported here.
"""

from lerobot_fdp.teleoperators.config_fr3_teleop import FR3KeyboardConfig, FR3SpaceMouseConfig
from lerobot_fdp.teleoperators.fr3_teleop import FR3Keyboard, FR3SpaceMouse, JointTargetIK

__all__ = ["FR3Keyboard", "FR3KeyboardConfig", "FR3SpaceMouse", "FR3SpaceMouseConfig", "JointTargetIK"]
