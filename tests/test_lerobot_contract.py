"""LeRobot's generic policy tests (``tests/policies/test_policies.py`` in huggingface/lerobot), run
for ``fdp``: those that need neither the hub nor a simulator. ``test_policy`` runs on the local tiny
dataset, with a dataset frame standing in for the environment's observation.
"""

import inspect
from copy import deepcopy

import pytest
import torch
from conftest import ACTION_DIM, TINY
from lerobot.configs import PreTrainedConfig
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.factory import make_dataset
from lerobot.policies.factory import (
    get_policy_class,
    make_policy,
    make_policy_config,
    make_pre_post_processors,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_fdp.policy import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

# LeRobot's ``dummy_dataset_metadata``: one square camera, a 6-dof arm's state and action.
JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
DUMMY_DATASET_FEATURES = {
    f"{OBS_IMAGES}.laptop": {"dtype": "video", "shape": (84, 84, 3), "names": ["height", "width", "channels"]},
    ACTION: {"dtype": "float32", "shape": (6,), "names": JOINTS},
    OBS_STATE: {"dtype": "float32", "shape": (6,), "names": JOINTS},
}


def default_config_with_dummy_features() -> FDPConfig:
    """``make_policy_config("fdp")`` (every default) with the dummy dataset's features, as LeRobot sets them."""
    policy_cfg = make_policy_config("fdp")
    features = dataset_to_policy_features(DUMMY_DATASET_FEATURES)
    policy_cfg.output_features = {key: ft for key, ft in features.items() if ft.type is FeatureType.ACTION}
    policy_cfg.input_features = {key: ft for key, ft in features.items() if key not in policy_cfg.output_features}
    return policy_cfg


def test_plugin_registers_fdp_like_the_lerobot_clis():
    register_third_party_plugins()  # what lerobot-train, lerobot-eval, ... call in main()
    assert "fdp" in PreTrainedConfig.get_known_choices()


def test_get_policy_and_config_classes():
    """LeRobot's check, which reads the real annotation of ``__init__``'s ``config`` (a postponed,
    string annotation fails it)."""
    policy_cls = get_policy_class("fdp")
    policy_cfg = make_policy_config("fdp")
    assert policy_cls is FDPPolicy and policy_cls.name == "fdp"
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert annotation is FDPConfig
    assert issubclass(policy_cfg.__class__, annotation)


def test_policy_defaults():
    get_policy_class("fdp")(default_config_with_dummy_features())


def test_save_and_load_pretrained(tmp_path):
    policy_cfg = default_config_with_dummy_features()
    policy_cls = get_policy_class("fdp")
    policy = policy_cls(policy_cfg)
    policy.to(policy_cfg.device)
    save_dir = tmp_path / f"test_save_and_load_pretrained_{policy_cls.__name__}"
    policy.save_pretrained(save_dir)
    loaded_policy = policy_cls.from_pretrained(save_dir, config=policy_cfg)
    torch.testing.assert_close(list(policy.parameters()), list(loaded_policy.parameters()), rtol=0, atol=0)


@pytest.mark.parametrize("multikey", [True, False])
def test_multikey_construction(multikey: bool):
    """LeRobot's check (written for ACT) that finer state/action keys beside ``observation.state`` and
    ``action`` leave the policy's state and action features those keys."""
    input_features = {OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(10,))}
    output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(5,))}
    if multikey:
        input_features = {
            f"{OBS_STATE}.subset1": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
            f"{OBS_STATE}.subset2": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(10,)),
        }
        output_features = {
            "action.first_three_motors": PolicyFeature(type=FeatureType.ACTION, shape=(3,)),
            "action.last_two_motors": PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(5,)),
        }
    config = FDPConfig(input_features=input_features, output_features=output_features, device="cpu")
    assert config.robot_state_feature == input_features[OBS_STATE]
    assert config.action_feature == output_features[ACTION]
    policy = FDPPolicy(FDPConfig(input_features=input_features, output_features=output_features, priority="prop", **TINY))
    assert policy.input_keys == (OBS_STATE,) and policy.config.action_feature.shape == (5,)


def test_policy(tiny_dataset):
    """LeRobot's ``test_policy`` without the simulator: make the policy through the train config, run
    ``forward`` on a dataset batch and ``select_action`` on a frame, neither mutating its input."""
    train_cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/tiny", root=str(tiny_dataset), episodes=[0]),
        policy=make_policy_config("fdp", push_to_hub=False, priority="prop>vision,env-state", **TINY),
    )
    train_cfg.validate()

    dataset = make_dataset(train_cfg)
    make_pre_post_processors(train_cfg.policy, None)
    policy = make_policy(train_cfg.policy, ds_meta=dataset.meta)
    assert isinstance(policy, PreTrainedPolicy)

    dataloader = torch.utils.data.DataLoader(dataset, num_workers=0, batch_size=2, shuffle=True, drop_last=True)
    batch = next(iter(dataloader))
    batch_ = deepcopy(batch)
    loss, _ = policy.forward(batch)
    assert loss.shape == () and torch.isfinite(loss)
    assert set(batch) == set(batch_), "Batch keys are not the same after a forward pass."
    assert all(
        torch.equal(batch[k], batch_[k]) if isinstance(batch[k], torch.Tensor) else batch[k] == batch_[k]
        for k in batch
    ), "Batch values are not the same after a forward pass."

    policy.reset()
    observation = {key: batch[key][:, -1] for key in train_cfg.policy.input_features}  # the current frame
    observation_ = deepcopy(observation)
    with torch.inference_mode():
        action = policy.select_action(observation)
    assert action.shape == (2, ACTION_DIM)
    assert set(observation) == set(observation_)
    assert all(torch.equal(observation[k], observation_[k]) for k in observation)
