"""Priority strings resolve to feature keys; bad ones fail naming the key and the available keys."""

import pytest

from lerobot_fdp.policy.priority import parse_priority

KEYS = [
    "observation.state",
    "observation.environment_state",
    "observation.images.wrist",
    "observation.images.front",
    "observation.tactile_left",
]


def test_aliases_resolve_to_feature_keys():
    priority = parse_priority("prop>vision", KEYS)
    assert priority.prioritized == ("observation.state",)
    assert priority.deprioritized == ("observation.images.wrist", "observation.images.front")


def test_explicit_keys_comma_groups_and_rest():
    priority = parse_priority("prop,observation.images.wrist>*", KEYS)
    assert priority.prioritized == ("observation.state", "observation.images.wrist")
    assert priority.deprioritized == (
        "observation.environment_state",
        "observation.images.front",
        "observation.tactile_left",
    )
    assert parse_priority("vision>tactile", KEYS).deprioritized == ("observation.tactile_left",)
    assert parse_priority("env-state", KEYS).groups == (("observation.environment_state",),)


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("prop>sound", "unknown modality 'sound'"),
        ("prop>observation.images.top", "'observation.images.top' is not an input"),
        ("prop>", "group 2 is empty"),
        ("prop,,vision", "group 1 is empty"),
        ("prop>prop,vision", "'observation.state' is in group 1 and group 2"),
        ("prop>pcd", "'pcd' matches no input feature"),
        ("prop>vision>tactile", "3 groups"),
    ],
)
def test_bad_priority_names_the_problem(spec, fragment):
    with pytest.raises(ValueError) as error:
        parse_priority(spec, KEYS)
    assert fragment in str(error.value)
    if "groups" not in fragment:
        assert "observation.images.wrist" in str(error.value)  # lists the available keys
