"""The LeRobot release the version-specific parts were written for and tested with: the data-path fixes
(``fixes_apply``, which leave LeRobot alone on any other) and the async-inference commands
(``deploy.checks.check_lerobot_version``, which refuse to start)."""

from __future__ import annotations

import logging

import lerobot

TESTED_LEROBOT_VERSION = "0.6.1"
"""``lerobot.__version__`` whose code the replaced methods and the async commands were read from."""

logger = logging.getLogger(__name__)
_warned: set[str] = set()


def fixes_apply(fix: str) -> bool:
    """True on LeRobot ``TESTED_LEROBOT_VERSION``; otherwise logs once per ``fix`` (a module name) and returns False."""
    if lerobot.__version__ == TESTED_LEROBOT_VERSION:
        return True
    if fix not in _warned:
        _warned.add(fix)
        logger.warning(
            "%s was written for LeRobot %s, this is LeRobot %s: leaving LeRobot's own methods in place.",
            fix, TESTED_LEROBOT_VERSION, lerobot.__version__,
        )
    return False
