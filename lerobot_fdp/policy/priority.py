"""Modality priority strings such as ``prop>vision`` mapped onto LeRobot feature keys.

A priority string has groups separated by ``>``. The first group holds the prioritised
modalities ``y^{1:k}`` that the base policy sees; the rest the de-prioritised ones ``y^{k+1:M}``
that only the residuals see. Two groups are the paper's factorisation (a base and one residual);
more groups chain it (``prop>env-state>vision``): level 0 is the base on the first group, level
``j`` a residual on the first ``j + 1`` groups over the frozen levels below it, by the chain rule
``p(a | y^1..y^n) ∝ p(a | y^1) prod_j p(y^j | a, y^1..y^{j-1})`` that extends the paper's
two-factor one. Within a group, entries are comma-joined and each entry is an alias or an explicit
feature key:

=============  ===========================================================================
alias          input features
=============  ===========================================================================
``prop``       LeRobot's ``observation.state`` (type ``STATE``); on a dataset without that
               key, every ``STATE`` feature the ``tactile``/``pcd`` rules leave
``env-state``  the ``ENV`` feature(s) (LeRobot's ``observation.environment_state``)
``vision``     every ``VISUAL`` feature, whatever its key (``observation.image``,
               ``observation.images.*``), except those the ``tactile``/``pcd`` rules claim
``tactile``    every key starting with ``observation.tactile`` (LeRobot has no type for it)
``pcd``        every key starting with ``observation.pointcloud`` (nor for this)
``*``          every input feature not named elsewhere in the string
=============  ===========================================================================

The types are LeRobot's ``FeatureType`` (``lerobot.utils.feature_utils.dataset_to_policy_features``
gives a dataset's: ``VISUAL`` for image and video features, ``ENV`` for
``observation.environment_state``, ``STATE`` for any other ``observation.*`` key), so
``--policy.priority=prop>vision`` means the same on PushT's ``observation.image`` as on ALOHA's
``observation.images.top``. Given bare keys rather than features, ``parse_priority`` types them by
LeRobot's key conventions (``feature_type``).

A single group (``prop,vision``) conditions one model on everything: the DP-DiT baseline.

``split_priority`` checks the syntax alone, when the config is parsed; ``parse_priority`` resolves
the entries to keys once the dataset's features are known.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import (
    OBS_ENV_STATE,
    OBS_IMAGE,
    OBS_IMAGES,
    OBS_PREFIX,
    OBS_STATE,
)

REST = "*"
_TYPE_ALIASES = {"prop": FeatureType.STATE, "env-state": FeatureType.ENV, "vision": FeatureType.VISUAL}
_PREFERRED_KEY = {"prop": OBS_STATE}  # where the dataset has it, 'prop' is this key alone (as before types)
_PREFIX_ALIASES = {"tactile": OBS_PREFIX + "tactile", "pcd": OBS_PREFIX + "pointcloud"}
ALIASES = ("prop", "env-state", "vision", *_PREFIX_ALIASES, REST)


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


def feature_type(key: str) -> FeatureType:
    """The ``FeatureType`` LeRobot gives an input key by its conventions alone (no dtype known):
    ``VISUAL`` for ``observation.image`` and ``observation.images.*``, ``ENV`` for
    ``observation.environment_state``, ``STATE`` for any other ``observation.*`` key."""
    if key == OBS_IMAGE or key.startswith(OBS_IMAGES + "."):
        return FeatureType.VISUAL
    if key == OBS_ENV_STATE:
        return FeatureType.ENV
    return FeatureType.STATE


def parse_priority(spec: str, available: Mapping[str, PolicyFeature] | Iterable[str]) -> ModalityPriority:
    """Resolve ``spec`` against the dataset's input features ``available``: a mapping of keys to
    LeRobot ``PolicyFeature`` (``config.input_features``), whose types the aliases follow, or bare
    keys, typed by ``feature_type``. Action features in a mapping are ignored.

    Raises ``ValueError`` naming the offending entry and the available keys with their types for a
    syntax error (``split_priority``), a feature key the dataset lacks, an alias matching none of its
    features, or a key in two groups.
    """
    if isinstance(available, Mapping):
        types = {key: feature.type for key, feature in available.items() if feature.type is not FeatureType.ACTION}
    else:
        types = {key: feature_type(key) for key in available}
    available = list(types)
    shown = describe_features(types)
    try:
        entries_per_group = split_priority(spec)
    except ValueError as error:
        raise ValueError(f"{error} Available keys: {shown}.") from None

    named = set()  # keys claimed by explicit entries; '*' takes what is left
    for entries in entries_per_group:
        for entry in entries:
            if entry != REST:
                named.update(_expand(entry, types, spec))
    owner: dict[str, int] = {}
    groups = []
    for index, entries in enumerate(entries_per_group):
        keys: list[str] = []
        for entry in entries:
            if entry == REST:
                expanded = [key for key in available if key not in named]
            else:
                expanded = _expand(entry, types, spec)
            if not expanded:
                raise ValueError(
                    f"{FLAG}='{spec}': '{entry}' matches no input feature of the dataset ({_RULES[entry]}). "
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


_RULES = {
    "prop": f"'prop' is {OBS_STATE}, or else the features of type STATE",
    "env-state": "'env-state' is the features of type ENV",
    "vision": "'vision' is the features of type VISUAL",
    "tactile": f"LeRobot has no type for tactile: 'tactile' is the keys starting with {_PREFIX_ALIASES['tactile']}",
    "pcd": f"LeRobot has no type for point clouds: 'pcd' is the keys starting with {_PREFIX_ALIASES['pcd']}",
    REST: "'*' is every input feature that no other entry names",
}


def describe_features(types: Mapping[str, FeatureType]) -> str:
    """``key (TYPE), ...`` for error messages; ``(none)`` when empty."""
    return ", ".join(f"{key} ({feature.value})" for key, feature in types.items()) or "(none)"


def _expand(entry: str, types: Mapping[str, FeatureType], spec: str) -> list[str]:
    """The keys of ``types`` that an entry other than ``*`` names (its syntax already checked)."""
    if entry in _PREFIX_ALIASES:
        return [key for key in types if key.startswith(_PREFIX_ALIASES[entry])]
    if entry in _TYPE_ALIASES:
        if _PREFERRED_KEY.get(entry) in types:
            return [_PREFERRED_KEY[entry]]
        keyed = tuple(_PREFIX_ALIASES.values())
        return [key for key, kind in types.items() if kind is _TYPE_ALIASES[entry] and not key.startswith(keyed)]
    if entry not in types:
        raise ValueError(
            f"{FLAG}='{spec}': feature key '{entry}' is not an input of the dataset. "
            f"Available keys: {describe_features(types)}."
        )
    return [entry]
