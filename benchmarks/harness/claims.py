"""The pre-registered claims, one verdict each, from the evidence roots' ``results.json``.

The pre-registration (BENCHMARKS.md, "Pre-registration") names what E1 and E2 test and how a claim is
judged: per training seed, the difference in success points between two policies tested on the same
50 episodes; a hierarchical bootstrap 95% interval (``benchmarks.harness.bootstrap.paired_difference``); a
claim **holds** when the interval excludes 0 in the paper's direction, **fails** when it excludes 0
the other way, and **cannot be told apart at this scale** otherwise, the paper's size of gap (where
it gives one) then said to be inside, above or below the interval.

The paper's claims (its robustness experiment, its block-pick S/M/L placement-range table, and its
low-data results):

- ``prop>vision`` beats DP-DiT under visual shifts by more than 40 points (the paper: colour and
  clutter; the pre-registered headline: occlusion on the narrow range);
- adapted with 5 demos by its residual alone, FDP ends ahead of DP-DiT fine-tuned on the same demos
  (the pre-registered form; the paper reports FDP gaining 15 points from adaptation, DP-DiT 10);
- a small placement range favours ``prop>vision``, a large one ``vision>prop``;
- trained to a plateau on 10 low-dimensional demonstrations, FDP beats DP-DiT by about 15 points (E2;
  no order was pre-registered, so both are shown).

Every shift of every comparison is printed, whether or not it was the pre-registered headline; a
claim is judged on the roots given (E1: ``--narrow`` and ``--wide``; E2: ``--lowdim``)::

    python -m benchmarks.harness.claims --narrow benchmarks/results/push-v3-vision-narrow \\
        --wide benchmarks/results/push-v3-vision-wide
    python -m benchmarks.harness.claims --lowdim benchmarks/results/push-v3-lowdim-plateau
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from benchmarks.harness.bootstrap import format_interval, format_per_seed, format_points, paired_difference, verdict

SHIFTED = ("color", "distractor", "occlusion")
ALL_SHIFTS = ("none", *SHIFTED)


@dataclass(frozen=True)
class Policy:
    """A row family of ``results.json``: a method with its priority (``""`` for DP-DiT)."""

    method: str
    priority: str = ""

    def __str__(self) -> str:
        names = {"dp_dit": "DP-DiT", "dp_dit_adapted": "DP-DiT fine-tuned",
                 "fdp_blockwise": "FDP", "fdp_blockwise_adapted": "FDP adapted"}
        name = names.get(self.method, self.method)
        return f"{name} `{self.priority}`" if self.priority else name


@dataclass(frozen=True)
class Claim:
    """``policy`` minus ``baseline`` on ``placement``, expected positive (by ``paper`` points, if given)."""

    text: str
    placement: str
    policy: Policy
    baseline: Policy
    shifts: tuple[str, ...]
    paper: float | None = None
    registered: tuple[str, ...] = ()  # the shifts the pre-registration named for this comparison


DP_DIT, DP_DIT_ADAPTED = Policy("dp_dit"), Policy("dp_dit_adapted")
PROP_FIRST, VISION_FIRST = Policy("fdp_blockwise", "prop>vision"), Policy("fdp_blockwise", "vision>prop")
PROP_FIRST_ADAPTED = Policy("fdp_blockwise_adapted", "prop>vision")
VISION_FIRST_ADAPTED = Policy("fdp_blockwise_adapted", "vision>prop")

E1_CLAIMS = (
    # pre-registered: prop>vision minus DP-DiT under occlusion on narrow (+40)
    Claim("prop>vision beats DP-DiT under a visual shift by 40+ points", "narrow", PROP_FIRST, DP_DIT,
          SHIFTED, paper=40, registered=("occlusion",)),
    Claim("prop>vision beats DP-DiT under a visual shift by 40+ points", "wide", PROP_FIRST, DP_DIT,
          SHIFTED, paper=40),
    # pre-registered: "the adaptation gain of FDP over DP-DiT" (no order named: both are shown)
    *(Claim("adapted by its residual, FDP beats fine-tuned DP-DiT", placement, adapted, DP_DIT_ADAPTED,
            SHIFTED, registered=SHIFTED)
      for placement in ("narrow", "wide") for adapted in (PROP_FIRST_ADAPTED, VISION_FIRST_ADAPTED)),
    Claim("a narrow range favours prop>vision", "narrow", PROP_FIRST, VISION_FIRST, ALL_SHIFTS),
    Claim("a narrow range favours prop>vision", "narrow", PROP_FIRST_ADAPTED, VISION_FIRST_ADAPTED, SHIFTED),
    # pre-registered: vision>prop minus prop>vision on wide (positive)
    Claim("a wide range favours vision>prop", "wide", VISION_FIRST, PROP_FIRST, ALL_SHIFTS, registered=ALL_SHIFTS),
    Claim("a wide range favours vision>prop", "wide", VISION_FIRST_ADAPTED, PROP_FIRST_ADAPTED, SHIFTED),
)

# E2, low-dimensional push-v3 at its default placement; pre-registered: FDP minus DP-DiT (+15), no order named
E2_CLAIMS = tuple(
    Claim("at low data FDP beats DP-DiT by 15 points", "default", Policy("fdp_blockwise", priority), DP_DIT,
          ("none",), paper=15, registered=("none",))
    for priority in ("env-state>prop", "prop>env-state")
)

# each root flag and the placement its rows (and its claims) have
ROOTS = {"narrow": "narrow", "wide": "wide", "lowdim": "default"}


def per_seed(results: list[dict], policy: Policy, shift: str) -> dict[int, tuple[float, int]]:
    """(success %, episodes) per training seed; a seed with two rows (another task or number of
    demonstrations in the same root) is an error rather than one of them chosen silently."""
    cells: dict[int, tuple[float, int]] = {}
    for row in results:
        if row["method"] == policy.method and row["priority"] == policy.priority and row["shift"] == shift:
            if row["seed"] in cells:
                raise ValueError(
                    f"{policy} on {shift!r} has two rows for seed {row['seed']} (task {row['task']!r}, "
                    f"{row['demos']} demos and another); a claim expects one task and one demo count a root"
                )
            cells[row["seed"]] = (row["success"], row["episodes"])
    return cells


def evaluate(claims: tuple[Claim, ...], results: dict[str, list[dict]]) -> list[dict]:
    """One entry per claim and shift that both policies have a seed of; ``results`` by placement."""
    rows = []
    for claim in claims:
        published = results.get(claim.placement, [])
        for shift in claim.shifts:
            ours, theirs = per_seed(published, claim.policy, shift), per_seed(published, claim.baseline, shift)
            if not set(ours) & set(theirs):
                continue
            result = paired_difference(ours, theirs)
            rows.append({"claim": claim, "shift": shift, **result, "verdict": verdict(result, claim.paper)})
    return rows


def markdown(rows: list[dict]) -> str:
    lines = [
        "| claim (the paper) | range | shift | difference | seeds | per seed (points) | mean | 95% CI | verdict |",
        "|---|---|---|---|---:|---|---:|---|---|",
    ]
    for row in rows:
        claim = row["claim"]
        headline = " (pre-registered)" if row["shift"] in claim.registered else ""
        lines.append(
            f"| {claim.text} | {claim.placement} | {row['shift']}{headline} | {claim.policy} − {claim.baseline} "
            f"| {len(row['seeds'])} | {format_per_seed(row['per_seed'])} "
            f"| {format_points(row['mean'])} | {format_interval(row['ci'])} | {row['verdict']} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--narrow", type=Path, help="E1's narrow-placement root (its results.json)")
    parser.add_argument("--wide", type=Path, help="E1's wide-placement root (its results.json)")
    parser.add_argument("--lowdim", type=Path, help="E2's root, low-dimensional at the default placement")
    parser.add_argument("--output", type=Path, help="also write the table here (markdown)")
    args = parser.parse_args()
    given = {flag: getattr(args, flag) for flag in ROOTS if getattr(args, flag) is not None}
    if not given:
        parser.error("give at least one root: --narrow and --wide (E1), --lowdim (E2)")
    results = {}
    for flag, root in given.items():
        path, placement = root / "results.json", ROOTS[flag]
        if not path.is_file():
            parser.error(f"--{flag}: {path} does not exist (expected an evidence root with its results.json)")
        results[placement] = [row for row in json.loads(path.read_text()) if row.get("placement") == placement]
        if not results[placement]:
            parser.error(f"--{flag}: {path} has no row with placement={placement!r}")
    table = markdown(evaluate((*E1_CLAIMS, *E2_CLAIMS), results))
    print(table)
    if args.output:
        args.output.write_text(table + "\n")


if __name__ == "__main__":
    main()
