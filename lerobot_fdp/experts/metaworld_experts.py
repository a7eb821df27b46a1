"""Metaworld's shipped scripted policies (``metaworld.policies.Sawyer<Task>V3Policy``) as experts.

They read the privileged 39-dim observation (``env.raw_obs``). Variety: Gaussian action noise
(``noise`` std, default 0.1) that the closed-loop policy recovers from.
"""

from __future__ import annotations

import numpy as np


_IRREGULAR = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}


def policy_class_name(task: str) -> str:
    """``"button-press-topdown-v3"`` -> ``"SawyerButtonPressTopdownV3Policy"``."""
    if task in _IRREGULAR:
        return _IRREGULAR[task]
    words = task.removesuffix("-v3").split("-")
    return "Sawyer" + "".join(w.capitalize() for w in words) + "V3Policy"


class MetaworldExpert:
    def __init__(self, task: str, noise: float = 0.1):
        import metaworld.policies as policies

        self.policy = getattr(policies, policy_class_name(task))()
        self.noise = noise

    def reset(self, env, rng: np.random.Generator) -> None:
        self.rng = rng

    def act(self, env) -> np.ndarray:
        action = np.asarray(self.policy.get_action(env.raw_obs), dtype=np.float32)
        if self.noise > 0:
            action = action + self.rng.normal(0.0, self.noise, action.shape).astype(np.float32)
        return np.clip(action, -1.0, 1.0)
