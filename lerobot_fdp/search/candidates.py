"""The candidates of a priority search and the ``lerobot-train`` runs that make them.

A candidate is a modality order and, for FDP, a composition:

- ``A>B`` with composition ``c``: FDP. A base run (``--policy.phase=base``, priority ``A>B``) learns
  on the prioritised group ``A`` alone; a residual run (``--policy.phase=residual
  --policy.composition=c --policy.base_selection=validation``) then learns on every modality with
  that base frozen. Its composed model has had the base's updates and the residual's.
- one group (``prop,env-state``, or ``dp-dit``: every modality of the dataset): one model on
  everything, the DP-DiT baseline (``--policy.phase=base`` with a single group).

Candidates whose prioritised group resolves to the same feature keys, in the same order, share one
base run: the base reads those keys only, so ``prop>env-state`` under ``blockwise`` and ``output``,
or ``prop>env-state`` and ``prop>vision``, train their base once.

By default the candidates are every ordered split of the dataset's modalities into a prioritised
and a de-prioritised group (``default_orders``), plus DP-DiT. A modality is an alias of
``lerobot_fdp.policy.priority`` that matches some input of the dataset (every camera together is
``vision``), or an input key that no alias names.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass

from lerobot_fdp.policy.priority import ALIASES, FLAG, REST, parse_priority

DP_DIT = "dp-dit"  # in --orders: one model on every modality of the dataset
COMPOSITIONS = ("blockwise", "output")  # the residual compositions whose loss is the composed model's


@dataclass(frozen=True)
class Run:
    """One ``lerobot-train`` run: its folder name under ``runs/``, the flags that define it, and the
    run whose best validated checkpoint it takes as its frozen base (residual runs)."""

    name: str
    flags: tuple[str, ...]
    base: str | None = None


@dataclass(frozen=True)
class Candidate:
    """An order (and composition) to rank; ``runs`` are its run names, the composed model's last."""

    name: str
    order: str
    composition: str | None  # None: one model on every modality of the order
    runs: tuple[str, ...]

    @property
    def is_fdp(self) -> bool:
        return self.composition is not None

    @property
    def composed_run(self) -> str:
        return self.runs[-1]

    @property
    def base_run(self) -> str | None:
        return self.runs[0] if self.is_fdp else None


def dataset_modalities(keys: list[str]) -> list[str]:
    """The modalities of input ``keys``: aliases that match a key (in ``ALIASES`` order), then the
    keys that no alias names."""
    modalities, covered = [], set()
    for alias in ALIASES:
        if alias == REST:
            continue
        try:
            matched = parse_priority(alias, keys).all_keys
        except ValueError:  # the dataset has no input of this modality
            continue
        modalities.append(alias)
        covered.update(matched)
    return modalities + [key for key in keys if key not in covered]


def default_orders(modalities: list[str]) -> list[str]:
    """Every split of ``modalities`` into a non-empty prioritised and a non-empty de-prioritised
    group (smaller prioritised groups first), then DP-DiT.

    >>> default_orders(["prop", "env-state"])
    ['prop>env-state', 'env-state>prop', 'dp-dit']
    """
    orders = []
    for size in range(1, len(modalities)):
        for first in itertools.combinations(modalities, size):
            rest = [modality for modality in modalities if modality not in first]
            orders.append(f"{','.join(first)}>{','.join(rest)}")
    return [*orders, DP_DIT]


def plan(orders: list[str], compositions: list[str], keys: list[str]) -> tuple[list[Candidate], dict[str, Run]]:
    """Resolve ``orders`` x ``compositions`` against the dataset's input ``keys``: the candidates (one
    per distinct order and composition; a one-group order once, whatever the compositions) and the
    runs they need, by name, bases before the residuals on them.

    Raises ``ValueError`` naming ``--orders`` or ``--compositions`` for an unknown alias, a modality
    the dataset lacks, a malformed order or an unknown composition, before anything is trained."""
    if not orders:
        raise ValueError("--orders is empty; give at least one order (e.g. 'prop>env-state') or 'dp-dit'.")
    for composition in compositions:
        if composition not in COMPOSITIONS:
            raise ValueError(f"--compositions: '{composition}' is not one of {', '.join(COMPOSITIONS)}.")
    if not compositions:
        raise ValueError(f"--compositions is empty; give one or more of {', '.join(COMPOSITIONS)}.")
    modalities = dataset_modalities(keys)
    candidates, runs, seen = [], {}, set()
    bases: dict[tuple[str, ...], str] = {}  # prioritised keys -> the base run that learns on them
    for written in orders:
        order = ",".join(modalities) if written == DP_DIT else written
        groups = _resolve(order, keys)
        for composition in compositions if len(groups) == 2 else [None]:
            if (groups, composition) in seen:
                continue
            seen.add((groups, composition))
            if composition is None:
                name = f"joint-{_tag(order)}"
                runs[name] = Run(name, _policy_flags("base", order))
                label = "DP-DiT" if set(groups[0]) == set(keys) else "joint"
                candidates.append(Candidate(f"{label} {order}", order, None, (name,)))
                continue
            if groups[0] not in bases:
                base = f"base-{_tag(order.split('>')[0])}"
                bases[groups[0]] = _unique(base, runs)
                runs[bases[groups[0]]] = Run(bases[groups[0]], _policy_flags("base", order))
            base = bases[groups[0]]
            residual = _unique(f"residual-{composition}-{_tag(order)}", runs)
            flags = (*_policy_flags("residual", order), f"--policy.composition={composition}",
                     "--policy.base_selection=validation")
            runs[residual] = Run(residual, flags, base=base)
            candidates.append(Candidate(f"FDP {composition} {order}", order, composition, (base, residual)))
    ordered = dict(sorted(runs.items(), key=lambda item: item[1].base is not None))  # bases first
    return candidates, ordered


def _resolve(order: str, keys: list[str]) -> tuple[tuple[str, ...], ...]:
    """The feature keys of each group of ``order``; errors name ``--orders``."""
    try:
        groups = parse_priority(order, keys).groups
    except ValueError as error:
        raise ValueError(str(error).replace(f"{FLAG}='{order}'", f"--orders '{order}'")) from None
    if len(groups) > 2:
        raise ValueError(
            f"--orders '{order}' has {len(groups)} groups; the search compares two-group orders (prioritised>rest) "
            "and DP-DiT. A chained order trains level by level (README, 'Chained priorities')."
        )
    return groups


def _policy_flags(phase: str, order: str) -> tuple[str, ...]:
    return ("--policy.type=fdp", f"--policy.phase={phase}", f"--policy.priority={order}")


def _tag(order: str) -> str:
    """A folder name for an order: ``env-state>prop`` -> ``env-state_gt_prop``, ``a,b`` -> ``a+b``."""
    return re.sub(r"[^A-Za-z0-9._+-]", "_", order.replace(">", "_gt_").replace(",", "+").replace("*", "rest"))


def _unique(name: str, runs: dict[str, Run]) -> str:
    if name in runs:  # two orders that differ only in characters a folder name cannot hold
        raise ValueError(f"--orders: two candidates would share the run folder '{name}'; write them with aliases.")
    return name
