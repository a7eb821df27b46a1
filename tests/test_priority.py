"""Priority strings resolve to feature keys; bad ones fail naming the key and the available keys."""

import draccus
import pytest
from conftest import tiny_config
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_fdp.policy import FDPConfig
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


def test_a_chain_of_groups_resolves_level_by_level():
    """``a>b>c``: the base reads a, level 1 reads a and b, level 2 everything, in that order."""
    priority = parse_priority("prop>env-state>vision,tactile", KEYS)
    state, env, wrist, front, tactile = KEYS
    assert priority.groups == ((state,), (env,), (wrist, front, tactile))
    assert priority.levels == ((state,), (state, env), (state, env, wrist, front, tactile))
    assert priority.prioritized == (state,) and priority.deprioritized == (env, wrist, front, tactile)
    assert [priority.group_of(key) for key in KEYS] == [0, 1, 2, 2, 2]


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("prop>sound", "unknown modality 'sound'"),
        ("prop>observation.images.top", "'observation.images.top' is not an input"),
        ("prop>", "group 2 is empty"),
        ("prop,,vision", "group 1 is empty"),
        ("prop>prop,vision", "'observation.state' is in group 1 and group 2"),
        ("prop>pcd", "'pcd' matches no input feature"),
        ("prop>vision>pcd", "'pcd' matches no input feature"),
        ("prop>vision>prop", "'observation.state' is in group 1 and group 3"),
    ],
)
def test_bad_priority_names_the_problem(spec, fragment):
    with pytest.raises(ValueError) as error:
        parse_priority(spec, KEYS)
    assert fragment in str(error.value)
    assert "observation.images.wrist" in str(error.value)  # lists the available keys


SYNTAX_ERRORS = [
    ("prop>", "group 2 is empty"),
    (">vision", "group 1 is empty"),
    ("", "group 1 is empty"),
    ("prop,,vision", "group 1 is empty"),
    (">>", "group 1 is empty"),
    ("prop>>vision", "group 2 is empty"),
    ("prop>lidar", "unknown modality 'lidar'"),
]


@pytest.mark.parametrize(("spec", "fragment"), SYNTAX_ERRORS)
def test_priority_syntax_errors_fail_when_the_config_is_built(spec, fragment):
    """No features are known yet (as while lerobot-train parses its flags): the syntax alone fails,
    naming the flag and the expected form."""
    with pytest.raises(ValueError) as error:
        FDPConfig(priority=spec, device="cpu")
    message = str(error.value)
    assert message.startswith(f"--policy.priority='{spec}'") and fragment in message
    assert "expected 'prioritised>rest'" in message and "prop, env-state, vision" in message


# On the command line, a value starting with '>' ('>>', '>vision') is read as YAML first and fails
# there (a YAML block scalar), also before any dataset is opened; these reach FDPConfig.
CLI_SYNTAX_ERRORS = [error for error in SYNTAX_ERRORS if error[0] and not error[0].startswith(">")]


@pytest.mark.parametrize(("spec", "fragment"), CLI_SYNTAX_ERRORS)
def test_priority_syntax_errors_fail_while_lerobot_train_parses_its_flags(spec, fragment):
    """draccus decodes --policy.* into FDPConfig before any dataset is opened (this repo id does not
    exist); the ValueError is the cause of its DecodingError, so the traceback shows it."""
    args = ["--policy.type=fdp", f"--policy.priority={spec}", "--policy.device=cpu", "--dataset.repo_id=local/none"]
    with pytest.raises(draccus.utils.DecodingError) as error:
        draccus.parse(TrainPipelineConfig, args=args)
    cause = error.value
    while cause is not None and not isinstance(cause, ValueError):
        cause = cause.__cause__ or cause.__context__
    assert cause is not None and str(cause).startswith(f"--policy.priority='{spec}'") and fragment in str(cause)


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [("prop>pcd", "'pcd' matches no input feature"), ("prop>observation.images.side", "is not an input")],
)
def test_key_errors_wait_for_the_features(spec, fragment):
    """A well-formed priority naming a modality the dataset lacks parses, and fails in
    validate_features, where the features are known, listing them."""
    config = tiny_config(priority=spec)
    with pytest.raises(ValueError) as error:
        config.validate_features()
    assert str(error.value).startswith(f"--policy.priority='{spec}'") and fragment in str(error.value)
    assert "observation.images.top" in str(error.value)


def features(**types):
    """Input features as lerobot-train hands them to FDP: key -> PolicyFeature of a LeRobot type."""
    shapes = {FeatureType.VISUAL: (3, 96, 96), FeatureType.STATE: (2,), FeatureType.ENV: (4,)}
    return {key.replace("__", "."): PolicyFeature(type=kind, shape=shapes[kind]) for key, kind in types.items()}


PUSHT = features(observation__image=FeatureType.VISUAL, observation__state=FeatureType.STATE)


def test_aliases_follow_lerobot_feature_types():
    """PushT's singular ``observation.image`` is VISUAL, so ``vision`` takes it (issue 53: it failed on
    the key prefix); a camera under any key, typed VISUAL, is vision; ENV is env-state."""
    assert parse_priority("prop>vision", PUSHT).groups == (("observation.state",), ("observation.image",))
    assert parse_priority("prop>vision", list(PUSHT)).groups == (("observation.state",), ("observation.image",))
    odd = features(observation__state=FeatureType.STATE, observation__cam=FeatureType.VISUAL,
                   observation__world=FeatureType.ENV, action=FeatureType.STATE)
    odd["action"] = PolicyFeature(type=FeatureType.ACTION, shape=(2,))
    priority = parse_priority("prop>env-state>vision", odd)
    assert priority.groups == (("observation.state",), ("observation.world",), ("observation.cam",))
    # No observation.state: prop is every STATE feature (tactile/pcd keys keep their key rules).
    joints = features(observation__joints=FeatureType.STATE, observation__gripper=FeatureType.STATE,
                      observation__tactile_left=FeatureType.STATE, observation__images__top=FeatureType.VISUAL)
    assert parse_priority("prop>vision,tactile", joints).groups == (
        ("observation.joints", "observation.gripper"), ("observation.images.top", "observation.tactile_left"))


def test_errors_name_the_keys_with_their_types_and_the_rule():
    with pytest.raises(ValueError) as error:
        parse_priority("prop>env-state", PUSHT)
    message = str(error.value)
    assert "'env-state' matches no input feature" in message and "features of type ENV" in message
    assert "Available keys: observation.image (VISUAL), observation.state (STATE)." in message
    with pytest.raises(ValueError) as error:
        parse_priority("prop>tactile", PUSHT)
    assert "LeRobot has no type for tactile: 'tactile' is the keys starting with observation.tactile" in str(
        error.value
    )


def test_pusht_layout_builds_prop_over_vision():
    """The config of issue 53's report: PushT's features through FDPConfig.validate_features."""
    config = tiny_config(priority="prop>vision", phase="cfg")
    config.input_features = dict(PUSHT)
    config.validate_features()
    assert config.resolved_priority.groups == (("observation.state",), ("observation.image",))
    assert list(config.image_features) == ["observation.image"]
