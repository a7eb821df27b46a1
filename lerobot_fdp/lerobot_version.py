"""The LeRobot versions the version-specific parts were checked on: the data-path fixes (``fixes_apply``,
which leave LeRobot alone on any other, or where LeRobot's code they replace is not the code they were
read from) and the async-inference commands (``deploy.checks.check_lerobot_version``, which refuse to
start). ``docs/lerobot-versions.md``: what was checked on each."""

from __future__ import annotations

import hashlib
import inspect
import logging

import lerobot

TESTED_LEROBOT_VERSION = "0.6.1"
"""The LeRobot release the replaced methods and the async commands were written for."""

TESTED_LEROBOT_VERSIONS = ("0.6.1", "0.6.2")
"""``lerobot.__version__`` values the fixes and the async commands were checked on: the 0.6.1 release, and
0.6.2 as LeRobot's main branch was at commit 7427f3180 (unreleased; ``docs/lerobot-versions.md``)."""

CHECKED_SOURCES: dict[str, dict[str, frozenset[str]]] = {
    # fix (its module) -> {LeRobot object it replaces or wraps: digests of the sources it was checked on}
    "lerobot_fdp.datasets.delta_query": {
        "lerobot.datasets.dataset_reader.DatasetReader._query_hf_dataset": frozenset({"336ace4535aca2dd"}),
    },
    "lerobot_fdp.datasets.resume_epoch": {
        "lerobot.datasets.sampler.EpisodeAwareSampler": frozenset({"fbed86384e3b5348"}),
        "lerobot.datasets.sampler.compute_sampler_state": frozenset({"1b79af9fdd2f7b1d"}),
    },
    "lerobot_fdp.policy.rollout_seeds": {
        "lerobot.scripts.lerobot_eval.rollout": frozenset({"ed85d8da2c46d662"}),
    },
}
"""The same digest on 0.6.1 and on main at 7427f3180: neither fix is made upstream there (LeRobot's
``_query_hf_dataset`` and ``EpisodeAwareSampler`` are unchanged, huggingface/lerobot#4392 and #4692 open)."""

logger = logging.getLogger(__name__)
_warned: set[str] = set()


def source_digest(obj) -> str | None:
    """The first 16 hex digits of the SHA-256 of ``obj``'s source (None where it has none)."""
    try:
        source = inspect.getsource(obj)
    except (OSError, TypeError):
        return None
    return hashlib.sha256(source.encode()).hexdigest()[:16]


def qualified_name(obj) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


def changed_sources(fix: str, originals) -> list[str]:
    """The names of those of ``originals`` (LeRobot's objects, as imported before any patch) whose source is
    not one ``fix`` was checked on (every one, for a fix ``CHECKED_SOURCES`` does not list)."""
    checked = CHECKED_SOURCES.get(fix, {})
    return [qualified_name(obj) for obj in originals if source_digest(obj) not in checked.get(qualified_name(obj), ())]


def fixes_apply(fix: str, *originals) -> bool:
    """True on a LeRobot of ``TESTED_LEROBOT_VERSIONS`` whose ``originals`` (the objects ``fix``, a module
    name, replaces or wraps) are the code it was checked on; otherwise logs once per ``fix`` and returns
    False."""
    if lerobot.__version__ not in TESTED_LEROBOT_VERSIONS:
        reason = f"was written for LeRobot {TESTED_LEROBOT_VERSION}, this is LeRobot {lerobot.__version__}"
    elif changed := changed_sources(fix, originals):
        reason = (f"replaces LeRobot's {', '.join(changed)}, whose code in LeRobot {lerobot.__version__} is not the "
                  "code it was checked on (LeRobot may have fixed what it fixes)")
    else:
        return True
    if fix not in _warned:
        _warned.add(fix)
        logger.warning("%s %s: leaving LeRobot's own methods in place.", fix, reason)
    return False
