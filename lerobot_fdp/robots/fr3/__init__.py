"""Franka Research 3 robot (``--robot.type=fr3``); backends are imported lazily."""

from lerobot_fdp.robots.fr3.config_fr3 import FR3Config
from lerobot_fdp.robots.fr3.fr3 import FR3

__all__ = ["FR3", "FR3Config"]
