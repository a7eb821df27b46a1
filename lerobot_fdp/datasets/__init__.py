"""Fixes for LeRobot 0.6.1's data loading: delta queries that decode only what they ask for, and a
resumed run's data order. Installed for runs that train an FDP policy (``install_lerobot_fixes``, called
when an ``FDPConfig`` is constructed), never by ``import lerobot_fdp`` alone (``docs/lerobot-fixes.md``)."""

from lerobot_fdp.datasets.delta_query import install as install_delta_query
from lerobot_fdp.datasets.resume_epoch import install as install_resume_epoch


def install_lerobot_fixes() -> None:
    """Both fixes, each unless its environment switch is off or LeRobot is not the release they were
    written for (idempotent). ``FDPConfig.__post_init__`` calls it: ``lerobot-train`` constructs the
    policy config (from its flags, or from ``--policy.path``/``--resume`` in ``cfg.validate()``) before it
    builds the dataset and the sampler, and forked DataLoader workers inherit the patched classes."""
    install_delta_query()
    install_resume_epoch()


__all__ = ["install_delta_query", "install_lerobot_fixes", "install_resume_epoch"]
