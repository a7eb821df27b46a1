"""Modality priority strings such as ``prop>vision`` mapped onto LeRobot feature keys.

A priority string has groups separated by ``>``. The first group holds the prioritised
modalities ``y^{1:k}`` that the base policy sees; the rest the de-prioritised ones ``y^{k+1:M}``
that only the residuals see. Two groups are the paper's factorisation (a base and one residual);
more groups chain it (``prop>env-state>vision``): level 0 is the base on the first group, level
``j`` a residual on the first ``j + 1`` groups over the frozen levels below it, by the chain rule
``p(a | y^1..y^n) ∝ p(a | y^1) prod_j p(y^j | a, y^1..y^{j-1})`` that extends the paper's
two-factor one. Within a group, entries are comma-joined and each entry is an alias or an explicit
feature key:

==============  =========================================================
alias           feature keys
==============  =========================================================
``prop``        ``observation.state``
``env-state``   ``observation.environment_state``
``vision``      every ``observation.images.*`` key
``tactile``     every key starting with ``observation.tactile``
``pcd``         every key starting with ``observation.pointcloud``
``*``           every input feature not named elsewhere in the string
==============  =========================================================

A single group (``prop,vision``) conditions one model on everything: the DP-DiT baseline.

``split_priority`` checks the syntax alone, when the config is parsed; ``parse_priority`` resolves
the entries to keys once the dataset's features are known.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_PREFIX, OBS_STATE

REST = "*"
_EXACT_ALIASES = {"prop": OBS_STATE, "env-state": OBS_ENV_STATE}
_PREFIX_ALIASES = {
    "vision": OBS_IMAGES + ".",
    "tactile": OBS_PREFIX + "tactile",
    "pcd": OBS_PREFIX + "pointcloud",
}
ALIASES = (*_EXACT_ALIASES, *_PREFIX_ALIASES, REST)


@dataclass(frozen=True)
class ModalityPriority:
    """Resolved priority: ``groups[0]`` is prioritised; ``all_keys`` is every key in priority order;
    ``levels[j]`` the keys level ``j`` reads (the first ``j + 1`` groups)."""

    groups: tuple[tuple[str, ...], ...]

    @property
    def prioritized(self) -> tuple[str, ...]:
        return self.groups[0]

    @property
    def deprioritized(self) -> tuple[str, ...]:
        return tuple(key for group in self.groups[1:] for key in group)

    @property
    def all_keys(self) -> tuple[str, ...]:
        return tuple(key for group in self.groups for key in group)

    @property
    def levels(self) -> tuple[tuple[str, ...], ...]:
        """The keys of each level: the base's (``levels[0]``), then each residual's, every one
        reading its own group and all groups before it."""
        return tuple(tuple(key for group in self.groups[: j + 1] for key in group) for j in range(len(self.groups)))

    def group_of(self, key: str) -> int:
        """The index of the group holding ``key``."""
        return next(index for index, group in enumerate(self.groups) if key in group)


FLAG = "--policy.priority"
EXPECTED = (
    "expected 'prioritised>rest' or a chain 'first>second>...', each group comma-joined aliases "
    f"({', '.join(ALIASES)}) or feature keys ({OBS_PREFIX}<name>), e.g. 'prop>vision'"
)


def split_priority(spec: str) -> tuple[tuple[str, ...], ...]:
    """The entries of each group of ``spec``, checked for syntax only, so that it can run while the
    config is parsed, before any dataset is open: no empty group or entry, and every entry an alias
    or a feature key. Raises ``ValueError`` naming ``--policy.priority`` and the expected form.
    Whether the keys exist is ``parse_priority``'s concern."""
    raw_groups = [group.strip() for group in spec.split(">")]
    groups = []
    for index, group in enumerate(raw_groups):
        entries = tuple(entry.strip() for entry in group.split(","))
        if not group or any(not entry for entry in entries):
            raise ValueError(f"{FLAG}='{spec}': group {index + 1} is empty; {EXPECTED}.")
        for entry in entries:
            if entry not in ALIASES and not entry.startswith(OBS_PREFIX):
                raise ValueError(f"{FLAG}='{spec}': unknown modality '{entry}'; {EXPECTED}.")
        groups.append(entries)
    return tuple(groups)


def parse_priority(spec: str, available: Iterable[str]) -> ModalityPriority:
    """Resolve ``spec`` against the dataset's input feature keys ``available``.

    Raises ``ValueError`` naming the offending entry and the available keys for a syntax error
    (``split_priority``), a feature key the dataset lacks, an alias matching none of its
    features, or a key in two groups.
    """
    available = list(available)
    shown = ", ".join(available) or "(none)"
    try:
        entries_per_group = split_priority(spec)
    except ValueError as error:
        raise ValueError(f"{error} Available keys: {shown}.") from None

    named = set()  # keys claimed by explicit entries; '*' takes what is left
    for entries in entries_per_group:
        for entry in entries:
            if entry != REST:
                named.update(_expand(entry, available, spec))
    owner: dict[str, int] = {}
    groups = []
    for index, entries in enumerate(entries_per_group):
        keys: list[str] = []
        for entry in entries:
            if entry == REST:
                expanded = [key for key in available if key not in named]
            else:
                expanded = _expand(entry, available, spec)
            if not expanded:
                raise ValueError(
                    f"{FLAG}='{spec}': '{entry}' matches no input feature of the dataset. "
                    f"Available keys: {shown}."
                )
            for key in expanded:
                if key in owner and owner[key] != index:
                    raise ValueError(
                        f"{FLAG}='{spec}': '{key}' is in group {owner[key] + 1} and group {index + 1}; "
                        f"each modality belongs to exactly one group. Available keys: {shown}."
                    )
                owner[key] = index
                if key not in keys:
                    keys.append(key)
        groups.append(tuple(keys))
    return ModalityPriority(tuple(groups))


def _expand(entry: str, available: list[str], spec: str) -> list[str]:
    """The keys of ``available`` that an entry other than ``*`` names (its syntax already checked)."""
    if entry in _EXACT_ALIASES:
        key = _EXACT_ALIASES[entry]
        return [key] if key in available else []
    if entry in _PREFIX_ALIASES:
        return [key for key in available if key.startswith(_PREFIX_ALIASES[entry])]
    if entry not in available:
        raise ValueError(
            f"{FLAG}='{spec}': feature key '{entry}' is not an input of the dataset. "
            f"Available keys: {', '.join(available) or '(none)'}."
        )
    return [entry]
