"""``lerobot-eval`` tells an FDP policy the env seed of each episode it rolls out.

LeRobot's ``lerobot_eval.rollout(env, policy, ..., seeds=...)`` resets the policy, then the envs with
``seeds`` (one per env, ``--seed`` plus the episode's index: the same episode gets the same seed at any
``--eval.batch_size``), and never shows the seeds to the policy. :func:`install` wraps that function so
that, for an FDP policy, ``policy.episode_noise.expect(seeds)`` runs first: each episode's sampling noise
is then keyed by its seed (``episode_noise``). For any other policy the wrapper calls LeRobot's function
with the same arguments and does nothing else.

Installed when an ``FDPPolicy`` is constructed in a process that has imported ``lerobot.scripts.lerobot_eval``
(``lerobot-eval``, and ``lerobot-train``'s evaluation during training), never by ``import lerobot_fdp``,
and only where ``rollout`` is the code it was read from (LeRobot 0.6.1, and main at 0.6.2:
:mod:`lerobot_fdp.lerobot_version`). Elsewhere, or with ``LEROBOT_FDP_LEROBOT_ROLLOUT_SEEDS=0``,
episodes are keyed by their first observation instead (``docs/lerobot-fixes.md``).
"""

from __future__ import annotations

import functools
import inspect
import os
import sys

from lerobot_fdp.lerobot_version import fixes_apply
from lerobot_fdp.policy.episode_noise import EpisodeNoise

ENV_SWITCH = "LEROBOT_FDP_LEROBOT_ROLLOUT_SEEDS"
EVAL_MODULE = "lerobot.scripts.lerobot_eval"


def _wrap(lerobot_rollout):
    signature = inspect.signature(lerobot_rollout)

    @functools.wraps(lerobot_rollout)
    def rollout(*args, **kwargs):
        arguments = signature.bind_partial(*args, **kwargs).arguments
        episode_noise = getattr(arguments.get("policy"), "episode_noise", None)
        if isinstance(episode_noise, EpisodeNoise):
            episode_noise.expect(arguments.get("seeds"))
        return lerobot_rollout(*args, **kwargs)

    rollout._fdp_wraps = lerobot_rollout
    return rollout


def install() -> bool:
    """Wrap ``lerobot_eval.rollout`` where that module is imported (idempotent). False, leaving LeRobot's
    function in place, when it is not imported, switched off by the environment, or not the code this
    was checked on."""
    module = sys.modules.get(EVAL_MODULE)
    if module is None:
        return False
    original = getattr(module.rollout, "_fdp_wraps", module.rollout)
    if os.environ.get(ENV_SWITCH, "1") == "0" or not fixes_apply(__name__, original):
        module.rollout = original
        return False
    if module.rollout is original:
        module.rollout = _wrap(original)
    return True


def uninstall() -> None:
    """Restore LeRobot's own ``rollout``."""
    module = sys.modules.get(EVAL_MODULE)
    if module is not None:
        module.rollout = getattr(module.rollout, "_fdp_wraps", module.rollout)
