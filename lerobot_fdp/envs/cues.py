"""A cue in the cameras that demonstrations make predictive but the task does not need (``--env.cue``, E5).

The cue is a square in the top-left corner of every camera frame whose colour shows the action the
robot executed last: red, green and blue from its first three dimensions, each mapped from [-1, 1] to
[0, 255] (a "copycat" cue, de Haan et al. 2019, "Causal Confusion in Imitation Learning"). In a
recorded demonstration it shows the expert's previous action, which predicts the next one; in an
evaluation, the policy's own. It is drawn on the rendered frame only: the simulation is the same with
and without it.

- ``none``: no square (the default).
- ``as_trained``: the previous action's colour (zero before the first step), as in training.
- ``neutral``: the square in constant mid-grey, whatever the action.
- ``flipped``: the colour of the negated previous action (inverted against training).
- ``random``: a colour drawn uniformly at every step, from the episode's seed: the control's training
  condition, where the cue predicts nothing.

``--env.cue_size``: the square's side as a fraction of the frame's shorter side, in (0, 1].
"""

from __future__ import annotations

import numpy as np

from lerobot_fdp.envs.specs import check_choice

CUES = ("none", "as_trained", "neutral", "flipped", "random")
_CUE_SEED_OFFSET = 104_729  # decorrelates the random cue's stream from the env's and the shifts'


def check_cue(cue: str, size: float) -> None:
    """Raise naming ``--env.cue`` / ``--env.cue_size`` and what they accept."""
    check_choice("--env.cue", cue, CUES)
    if not 0 < size <= 1:
        raise ValueError(f"--env.cue_size must be in (0, 1] (a fraction of the frame's side), got {size}")


class ActionCue:
    """The cue of one env: ``reset`` at each episode, ``executed`` after each step, ``draw`` on each frame."""

    def __init__(self, condition: str = "none", size: float = 0.25):
        check_cue(condition, size)
        self.condition, self.size = condition, float(size)
        self._previous = np.zeros(3)
        self._rng = np.random.default_rng()
        self._colour = self._colour_now()

    def reset(self, seed: int | None) -> None:
        self._previous = np.zeros(3)
        if seed is not None:
            self._rng = np.random.default_rng(seed + _CUE_SEED_OFFSET)
        self._colour = self._colour_now()

    def executed(self, action) -> None:
        """The action the robot just executed: the next frames show it."""
        values = np.asarray(action, dtype=np.float64).reshape(-1)[:3]
        self._previous = np.pad(values, (0, 3 - values.size))
        self._colour = self._colour_now()

    def _colour_now(self) -> np.ndarray:
        if self.condition == "neutral":
            shown = np.zeros(3)
        elif self.condition == "random":
            shown = self._rng.uniform(-1.0, 1.0, 3)
        else:
            shown = -self._previous if self.condition == "flipped" else self._previous
        return np.round((np.clip(shown, -1.0, 1.0) + 1.0) * 127.5).astype(np.uint8)  # (3,) RGB

    def draw(self, image: np.ndarray) -> np.ndarray:
        """``image`` (H, W, 3) uint8 with the cue in its top-left corner (a copy; unchanged for ``none``)."""
        if self.condition == "none":
            return image
        side = max(1, round(self.size * min(image.shape[:2])))
        image = image.copy()
        image[:side, :side] = self._colour
        return image
