"""Keeping the default process group alive until interpreter exit, so that a multi-process run ends.

At the end of ``torchrun ... lerobot-train`` on gloo (CPU), accelerate's ``end_training`` destroys the
default process group, and the last reference to it is then the one DDP's ``Reducer`` holds. When
``train()`` returns, the Reducer is freed with the GIL held, so the group's gloo destructor joins its
worker threads while holding the GIL; a worker still releasing the work of the last barrier needs
the GIL to drop that work's tensors, and both wait forever (torch 2.11: one two-process run in 14
hung after "End of training", every checkpoint written; py-spy shows ``~ProcessGroupGloo`` in
``~Reducer`` on the main thread and ``~AsyncBarrierWork`` waiting for the GIL on a gloo thread).

Holding one more reference from the first training step on moves the group's destruction from the
Reducer to an ``atexit`` handler, which runs once the worker threads have long gone idle.
"""

from __future__ import annotations

import atexit

import torch.distributed as dist

_HELD: list = []  # the default process group, once held


def hold_default_process_group() -> None:
    """Hold a reference to the initialised default process group until exit (once per process;
    nothing when the run has a single process without one)."""
    if _HELD or not (dist.is_available() and dist.is_initialized()):
        return
    _HELD.append(dist.group.WORLD)
    atexit.register(release_default_process_group)


def release_default_process_group() -> None:
    """Drop the held reference (at exit; the group is destroyed here if nothing else holds it)."""
    _HELD.clear()
