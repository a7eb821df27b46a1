"""Dataset loading fixes for LeRobot's ``LeRobotDataset`` (installed when ``lerobot_fdp`` is imported)."""

from lerobot_fdp.datasets.delta_query import install as install_delta_query

__all__ = ["install_delta_query"]
