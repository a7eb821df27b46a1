"""Scripted experts for recording demonstrations (privileged simulator state allowed).

``make_expert(env_type, task)`` -> an object with ``reset(env, rng)`` and ``act(env) -> action``.
"""

from __future__ import annotations

ADROIT_EXPERTS = ("door", "relocate")  # Adroit tasks with a scripted expert


def make_expert(env_type: str, task: str, noise: float | None = None):
    if env_type == "adroit":
        if task == "door":
            from lerobot_fdp.experts.adroit_door import DoorExpert

            return DoorExpert() if noise is None else DoorExpert(noise=noise)
        if task == "relocate":
            from lerobot_fdp.experts.adroit_relocate import RelocateExpert

            return RelocateExpert() if noise is None else RelocateExpert(noise=noise)
        raise ValueError(f"No scripted expert for adroit task {task!r}; available: {', '.join(ADROIT_EXPERTS)}")
    if env_type == "metaworld":
        from lerobot_fdp.experts.metaworld_experts import MetaworldExpert

        return MetaworldExpert(task) if noise is None else MetaworldExpert(task, noise=noise)
    if env_type == "pusht":  # LeRobot's --env.type=pusht (gym-pusht); deterministic, so no noise
        from lerobot_fdp.experts.pusht import PushTExpert

        return PushTExpert()
    raise ValueError(f"Unknown env {env_type!r}; valid: adroit, metaworld, pusht")
