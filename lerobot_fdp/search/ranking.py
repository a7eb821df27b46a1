"""Ranking the candidates of a priority search, and whether two rankings agree.

The validation ranking orders candidates by the held-out denoising loss of their composed model
(lower first). The evaluation ranking orders them by ``lerobot-eval``'s success rate, ties broken by
mean return (higher first): short evaluations of weak policies often tie at 0% success, and the
return still tells how far the episodes got.

Two rankings agree on a pair of candidates when both put the same one first. A pair tied in one of
them (equal loss, or equal success and return) is counted as tied, neither agreeing nor disagreeing.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass


@dataclass(frozen=True)
class Scored:
    """A candidate's numbers: held-out loss and, when evaluated, success % and mean return."""

    name: str
    validation_loss: float
    success: float | None = None
    mean_return: float | None = None

    @property
    def evaluated(self) -> bool:
        return self.success is not None


def validation_ranking(scores: list[Scored]) -> list[str]:
    """Names, lowest held-out loss first (ties keep the given order)."""
    return [s.name for s in sorted(scores, key=lambda s: s.validation_loss)]


def evaluation_ranking(scores: list[Scored]) -> list[str]:
    """Names of the evaluated candidates, highest success first, ties by higher mean return."""
    evaluated = [s for s in scores if s.evaluated]
    return [s.name for s in sorted(evaluated, key=lambda s: (-s.success, -s.mean_return))]


@dataclass(frozen=True)
class Disagreement:
    by_validation: str  # the candidate the held-out loss prefers
    by_evaluation: str  # the one the evaluation prefers
    decided_by: str  # "success" or "mean return" (success tied)


@dataclass(frozen=True)
class Agreement:
    pairs: int
    agreeing: int
    tied: int
    disagreements: tuple[Disagreement, ...]

    @property
    def agrees(self) -> bool:
        return not self.disagreements


def pairwise_agreement(scores: list[Scored]) -> Agreement:
    """Compare the two rankings on every pair of evaluated candidates."""
    evaluated = [s for s in scores if s.evaluated]
    agreeing = tied = 0
    disagreements = []
    for a, b in itertools.combinations(evaluated, 2):
        if a.validation_loss == b.validation_loss:
            tied += 1
            continue
        by_validation, other = (a, b) if a.validation_loss < b.validation_loss else (b, a)
        if by_validation.success != other.success:
            decided_by, evaluation_prefers_it = "success", by_validation.success > other.success
        elif by_validation.mean_return != other.mean_return:
            decided_by, evaluation_prefers_it = "mean return", by_validation.mean_return > other.mean_return
        else:
            tied += 1
            continue
        if evaluation_prefers_it:
            agreeing += 1
        else:
            disagreements.append(Disagreement(by_validation.name, other.name, decided_by))
    pairs = len(evaluated) * (len(evaluated) - 1) // 2
    return Agreement(pairs, agreeing, tied, tuple(disagreements))


def agreement_line(scores: list[Scored], agreement: Agreement) -> str:
    """One sentence: do the rankings agree, and on which pairs do they not (with the numbers)."""
    by_name = {s.name: s for s in scores}
    counts = f"{agreement.agreeing} of {agreement.pairs} pairs agree" + (
        f", {agreement.tied} tied" if agreement.tied else ""
    )
    if agreement.agrees:
        return f"The validation-loss and success rankings agree ({counts})."
    details = []
    for d in agreement.disagreements:
        v, e = by_name[d.by_validation], by_name[d.by_evaluation]
        if d.decided_by == "success":
            evaluation = f"success prefers {e.name}, {e.success:g}% > {v.success:g}%"
        else:
            evaluation = (f"success ties at {e.success:g}%, mean return prefers {e.name}, "
                          f"{e.mean_return:.1f} > {v.mean_return:.1f}")
        details.append(f"{v.name} vs {e.name} (held-out loss prefers {v.name}, "
                       f"{v.validation_loss:.4f} < {e.validation_loss:.4f}; {evaluation})")
    return f"The validation-loss and success rankings disagree ({counts}): " + "; ".join(details) + "."
