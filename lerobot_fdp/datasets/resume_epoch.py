"""A resumed run's data order that survives accelerate's epoch counter (LeRobot 0.6.1).

``lerobot-train --resume=true`` puts LeRobot's ``EpisodeAwareSampler`` at the step it stopped:
``load_state_dict({"epoch": e, "start_index": i})``, the order of an epoch being a pure function of
``(seed, epoch)``. The loader is then ``accelerator.prepare``-d, and accelerate's ``DataLoaderShard``
calls ``set_epoch(self.iteration)`` at the start of every pass, its ``iteration`` counting from 0 in
the new process. So a run resumed after its first epoch replays epoch 0's order from ``i`` instead of
epoch ``e``'s, and every later epoch is the one ``e`` passes earlier (huggingface/lerobot#4692, open;
a resume inside epoch 0 is unaffected, as the two coincide there; docs/training.md, "Resuming").

:func:`install` makes ``load_state_dict`` remember the restored epoch and ``set_epoch`` count from it:
``set_epoch(k)`` after loading epoch ``e`` selects epoch ``e + k``. An uninterrupted run never loads a
state, so its order is unchanged; a resumed one now continues the uninterrupted run's order sample for
sample (``tests/test_resume_epoch.py``, and bit-exact weights across an epoch boundary in
``tests/test_resume.py``). Installed for runs that train an FDP policy (when an ``FDPConfig`` is
constructed), never by ``import lerobot_fdp`` alone, and only where LeRobot's sampler is the code it was
read from (0.6.1, and main at 0.6.2: :mod:`lerobot_fdp.lerobot_version`); set
``LEROBOT_FDP_LEROBOT_RESUME_EPOCH=0`` to keep LeRobot's methods (``docs/lerobot-fixes.md``). The other half of #4692 (with several
processes, accelerate pads an uneven last batch from the start of the sliced epoch) is not addressed.
"""

from __future__ import annotations

import os

from lerobot.datasets.sampler import EpisodeAwareSampler, compute_sampler_state

from lerobot_fdp.lerobot_version import fixes_apply

ENV_SWITCH = "LEROBOT_FDP_LEROBOT_RESUME_EPOCH"
_lerobot_load_state_dict = EpisodeAwareSampler.load_state_dict
_lerobot_set_epoch = EpisodeAwareSampler.set_epoch


def load_state_dict(self: EpisodeAwareSampler, state: dict) -> None:
    """LeRobot's ``load_state_dict``, remembering the restored epoch for :func:`set_epoch`."""
    _lerobot_load_state_dict(self, state)
    self._fdp_resumed_epoch = int(state["epoch"])


def set_epoch(self: EpisodeAwareSampler, epoch: int) -> None:
    """Pass ``epoch`` since the restored state (accelerate's count): the restored epoch plus ``epoch``."""
    _lerobot_set_epoch(self, getattr(self, "_fdp_resumed_epoch", 0) + epoch)


def install() -> bool:
    """Patch ``EpisodeAwareSampler`` (idempotent). False, with LeRobot's methods kept, when switched off
    by the environment, on a LeRobot release it was not checked on, or where LeRobot's sampler is not the
    code it was read from (``lerobot_version.fixes_apply``)."""
    if os.environ.get(ENV_SWITCH, "1") == "0" or not fixes_apply(__name__, EpisodeAwareSampler, compute_sampler_state):
        uninstall()
        return False
    EpisodeAwareSampler.load_state_dict = load_state_dict
    EpisodeAwareSampler.set_epoch = set_epoch
    return True


def uninstall() -> None:
    """Restore LeRobot's own methods."""
    EpisodeAwareSampler.load_state_dict = _lerobot_load_state_dict
    EpisodeAwareSampler.set_epoch = _lerobot_set_epoch
