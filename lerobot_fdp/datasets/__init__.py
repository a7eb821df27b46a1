"""Fixes for LeRobot 0.6.1's data loading (installed when ``lerobot_fdp`` is imported): delta queries
that decode only what they ask for, and a resumed run's data order."""

from lerobot_fdp.datasets.delta_query import install as install_delta_query
from lerobot_fdp.datasets.resume_epoch import install as install_resume_epoch

__all__ = ["install_delta_query", "install_resume_epoch"]
