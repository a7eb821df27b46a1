"""The LeRobot release the data-path fixes were written for, and the check each ``install`` makes."""

from __future__ import annotations

import logging

import lerobot

FIXED_RELEASE = "0.6.1"
"""``lerobot.__version__`` the replaced methods were read from; on any other release they are left alone."""

logger = logging.getLogger(__name__)
_warned: set[str] = set()


def fixes_apply(fix: str) -> bool:
    """True on LeRobot ``FIXED_RELEASE``; otherwise logs once per ``fix`` (a module name) and returns False."""
    if lerobot.__version__ == FIXED_RELEASE:
        return True
    if fix not in _warned:
        _warned.add(fix)
        logger.warning(
            "%s was written for LeRobot %s, this is LeRobot %s: leaving LeRobot's own methods in place.",
            fix, FIXED_RELEASE, lerobot.__version__,
        )
    return False
