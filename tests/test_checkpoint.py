"""Checkpoints: exact round trips, self-contained residual checkpoints, pinned base statistics."""

import shutil
import sys
from pathlib import Path

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config
from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.datasets.factory import make_dataset
from lerobot.policies.factory import make_policy
from lerobot.processor import NormalizerProcessorStep
from safetensors.torch import load_file

from lerobot_fdp.policy import FDPConfig
from lerobot_fdp.policy.base_checkpoint import load_normalizer_stats
from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.processor_fdp import make_fdp_pre_post_processors

OBS_KEYS = ("observation.state", "observation.environment_state", "observation.images.top")


def trained(policy: FDPPolicy, steps: int = 3) -> FDPPolicy:
    """A few optimizer steps with EMA, as lerobot-train runs them."""
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    policy.train()
    for step in range(steps):
        loss, _ = policy.forward(random_batch(seed=step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    return policy


def sampled_actions(policy: FDPPolicy) -> torch.Tensor:
    policy.eval()
    batch = {key: value for key, value in random_batch(seed=9).items() if key in OBS_KEYS}
    noise = torch.randn(4, policy.config.horizon, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    return policy.predict_action_chunk(batch, noise=noise)


def assert_exact_round_trip(policy: FDPPolicy, directory) -> FDPPolicy:
    expected = sampled_actions(policy)
    policy.save_pretrained(directory)
    saved_keys = set(load_file(directory / "model.safetensors"))
    assert saved_keys == set(policy.state_dict()), saved_keys ^ set(policy.state_dict())
    loaded = FDPPolicy.from_pretrained(directory)
    assert set(loaded.state_dict()) == saved_keys
    assert torch.equal(sampled_actions(loaded), expected)
    return loaded


def test_base_round_trip_is_bit_exact_and_saves_the_ema_weights(tmp_path):
    torch.manual_seed(0)
    policy = trained(FDPPolicy(tiny_config(priority="prop,vision,env-state", ema_decay=0.5)))
    policy.eval()  # EMA weights in
    ema_weights = {k: v.clone() for k, v in policy.state_dict().items()}
    assert_exact_round_trip(policy, tmp_path / "ckpt")
    saved = load_file(tmp_path / "ckpt" / "model.safetensors")
    assert all(torch.equal(saved[k], ema_weights[k]) for k in saved)


@pytest.mark.parametrize(("composition", "zero_layer"), [("blockwise", "conv"), ("blockwise", "linear"), ("output", "conv")])
def test_residual_checkpoint_is_self_contained(tmp_path, composition, zero_layer):
    torch.manual_seed(0)
    base = trained(FDPPolicy(tiny_config(priority="prop>vision,env-state")))
    base.save_pretrained(tmp_path / "base")
    fdp = FDPPolicy(
        tiny_config(
            priority="prop>vision,env-state",
            phase="residual",
            composition=composition,
            zero_layer=zero_layer,
            base_path=str(tmp_path / "base"),
        )
    )
    trained(fdp)
    shutil.rmtree(tmp_path / "base")  # the residual checkpoint must not need it any more
    loaded = assert_exact_round_trip(fdp, tmp_path / "fdp")
    assert loaded.config.base_path is None and loaded.config.base_source == str(tmp_path / "base")
    base.eval()  # the saved base holds its EMA weights
    base_weights = {k: v for k, v in loaded.state_dict().items() if k.startswith("base.")}
    assert base_weights and all(torch.equal(v, base.state_dict()[k]) for k, v in base_weights.items())


def test_building_a_policy_leaves_its_config_as_it_was(tmp_path):
    """Two residual policies from one config (a notebook habit) both load the base; the config is unchanged."""
    import draccus

    base = trained(FDPPolicy(tiny_config(priority="prop>vision,env-state")))
    base.save_pretrained(tmp_path / "base")
    base.eval()
    config = tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(tmp_path / "base"))
    FDPPolicy(config)
    before = draccus.encode(config)
    for _ in range(2):
        policy = FDPPolicy(config)
        assert draccus.encode(config) == before and config.base_path == str(tmp_path / "base")
        weights = {k: v for k, v in policy.state_dict().items() if k.startswith("base.")}
        assert weights and all(torch.equal(v, base.state_dict()[k]) for k, v in weights.items())
    policy.save_pretrained(tmp_path / "fdp")  # the saved config is self-contained; the one in memory unchanged
    assert draccus.encode(config) == before
    saved = FDPConfig.from_pretrained(tmp_path / "fdp")
    assert saved.base_path is None and saved.base_source == str(tmp_path / "base")


def test_base_checkpoint_whose_features_do_not_match_is_rejected(tmp_path):
    FDPPolicy(tiny_config(priority="prop>vision")).save_pretrained(tmp_path / "base")
    with pytest.raises(ValueError, match="observation.environment_state"):
        FDPPolicy(tiny_config(priority="env-state>prop", phase="residual", base_path=str(tmp_path / "base")))
    wider = tiny_config(priority="prop>vision", phase="residual", base_path=str(tmp_path / "base"))
    wider.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (7,))
    with pytest.raises(ValueError, match=r"observation\.state.*\[5\].*\[7\]|\[7\].*\[5\]"):
        FDPPolicy(wider)


def test_residual_takes_unset_architecture_fields_from_the_base_and_rejects_explicit_ones(tmp_path):
    like_the_base = dict(n_layers=3, horizon=12, crop_shape=(28, 28))
    FDPPolicy(tiny_config(**like_the_base)).save_pretrained(tmp_path / "base")
    config = FDPConfig(
        input_features=tiny_config().input_features,
        output_features=tiny_config().output_features,
        phase="residual",
        base_path=str(tmp_path / "base"),
    )
    assert config.n_layers is None and config.horizon is None  # parsing reads no file
    assert config.action_delta_indices == list(range(-1, 11))  # the dataset window is the base's
    assert (config.n_layers, config.dim_model, config.horizon, config.crop_shape) == (3, 32, 12, (28, 28))
    policy = FDPPolicy(config)
    assert len(policy.model.base.dit.blocks) == len(policy.model.residual.blocks) == 3
    FDPPolicy(tiny_config(phase="residual", base_path=str(tmp_path / "base"), **like_the_base))  # agreeing flags
    for flag, value in (("n_layers", 12), ("n_layers", 4), ("horizon", 16), ("crop_shape", (24, 24))):
        explicit = tiny_config(phase="residual", base_path=str(tmp_path / "base"), **{**like_the_base, flag: value})
        with pytest.raises(ValueError, match=rf"--policy\.{flag}=.*conflicts with the base checkpoint"):
            FDPPolicy(explicit)  # 12 and 16 are the paper's defaults: still an explicit flag


def test_residual_takes_the_normalisation_mapping_from_the_base_and_rejects_another(tmp_path):
    """normalization_mapping is base-defined: unset, a residual normalises as its base did (here
    STATE by mean and std, not the default min-max); set to anything else, it is refused."""
    base_mapping = {**FDPConfig(device="cpu").normalization_mapping, "STATE": NormalizationMode.MEAN_STD}
    assert FDPConfig(device="cpu").normalization_mapping["STATE"] is NormalizationMode.MIN_MAX
    base_config = tiny_config(normalization_mapping=base_mapping)
    FDPPolicy(base_config).save_pretrained(tmp_path / "base")
    make_fdp_pre_post_processors(base_config, _stats(0.0))[0].save_pretrained(tmp_path / "base")
    config = tiny_config(phase="residual", base_path=str(tmp_path / "base"))
    assert config.normalization_mapping is None  # parsing reads no file
    preprocessor, postprocessor = make_fdp_pre_post_processors(config, _stats(3.0))  # before the policy
    assert config.normalization_mapping == base_mapping
    normalizer = next(step for step in preprocessor.steps if isinstance(step, NormalizerProcessorStep))
    assert normalizer.norm_map[FeatureType.STATE] is NormalizationMode.MEAN_STD
    assert postprocessor.steps[0].norm_map[FeatureType.ACTION] is NormalizationMode.MIN_MAX
    FDPPolicy(tiny_config(phase="residual", base_path=str(tmp_path / "base"), normalization_mapping=base_mapping))
    explicit = tiny_config(phase="residual", base_path=str(tmp_path / "base"),
                           normalization_mapping={**base_mapping, "STATE": NormalizationMode.MIN_MAX})
    with pytest.raises(ValueError, match=r"--policy\.normalization_mapping=.*'STATE': 'MIN_MAX'.*conflicts with the "
                                         r"base checkpoint.*'STATE': 'MEAN_STD'"):
        FDPPolicy(explicit)


def test_parsing_a_residual_config_does_no_io(tmp_path):
    config = tiny_config(phase="residual", base_path=str(tmp_path / "missing"))
    assert config.base_path == str(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="--policy.base_path=.*missing"):
        config.observation_delta_indices


def test_a_base_whose_prioritised_features_come_in_another_order_is_rejected(tmp_path):
    FDPPolicy(tiny_config(priority="prop,env-state>vision")).save_pretrained(tmp_path / "base")
    with pytest.raises(ValueError, match=r"orders the base's features as \['observation.environment_state', "
                                         r"'observation.state'\].*write them in the base's order"):
        FDPPolicy(tiny_config(priority="env-state,prop>vision", phase="residual", base_path=str(tmp_path / "base")))
    FDPPolicy(tiny_config(priority="prop,env-state>vision", phase="residual", base_path=str(tmp_path / "base")))


def test_a_checkpoint_saved_before_the_layout_change_loads_and_samples_bit_exactly():
    """tests/data/legacy_v0_1: a block-wise FDP checkpoint written by lerobot-fdp 0.1.0 at commit
    1c0a99b (flat modules, architecture defaults as plain values), with an action chunk it sampled
    (on 2 threads: other thread counts may round matmuls differently, hence the 1e-5 tolerance)."""
    directory = Path(__file__).parent / "data" / "legacy_v0_1"
    policy = FDPPolicy.from_pretrained(directory)
    assert set(load_file(directory / "model.safetensors")) == set(policy.state_dict())  # every key, no more
    expected = load_file(directory / "expected.safetensors")
    observations = {key: value for key, value in expected.items() if key.startswith("observation.")}
    assert policy.config.phase == "residual" and policy.config.base_source == "legacy_base"
    chunk = policy.predict_action_chunk(observations, noise=expected["noise"])
    torch.testing.assert_close(chunk, expected["chunk"], rtol=0, atol=1e-5)


def _stats(offset: float) -> dict:
    def vector(n):
        return {
            "min": torch.full((n,), -1.0 + offset),
            "max": torch.full((n,), 1.0 + offset),
            "mean": torch.full((n,), offset),
            "std": torch.ones(n),
        }

    image = {k: torch.full((3, 1, 1), v + offset) for k, v in (("mean", 0.5), ("std", 0.2), ("min", 0), ("max", 1))}
    return {
        "observation.state": vector(5),
        "observation.environment_state": vector(4),
        "observation.images.top": image,
        "action": vector(3),
    }


def test_residual_phase_normalises_with_the_base_statistics(tmp_path):
    base_config = tiny_config(priority="prop>vision,env-state")
    FDPPolicy(base_config).save_pretrained(tmp_path / "base")
    preprocessor, _ = make_fdp_pre_post_processors(base_config, _stats(0.0))
    preprocessor.save_pretrained(tmp_path / "base")

    # The residual is trained on another dataset (few-shot adaptation) whose statistics differ.
    config = tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(tmp_path / "base"))
    preprocessor, postprocessor = make_fdp_pre_post_processors(config, _stats(3.0))
    preprocessor.save_pretrained(tmp_path / "fdp")
    stats = load_normalizer_stats(str(tmp_path / "fdp"))
    for key in ("observation.state", "action"):  # the base's inputs and its action space
        assert torch.equal(torch.as_tensor(stats[key]["min"]), torch.full((len(stats[key]["min"]),), -1.0)), key
    for key in ("observation.environment_state", "observation.images.top"):  # residual-only: new data
        assert torch.allclose(torch.as_tensor(stats[key]["mean"]).flatten()[0], torch.tensor(3.0 + (0.5 if "images" in key else 0.0)))
    unnormalizer = postprocessor.steps[0]
    assert torch.equal(torch.as_tensor(unnormalizer.stats["action"]["max"]), torch.ones(3))


def test_adapting_an_fdp_checkpoint_starts_from_its_base_and_residual(tmp_path):
    torch.manual_seed(0)
    FDPPolicy(tiny_config(priority="prop>vision,env-state")).save_pretrained(tmp_path / "base")
    fdp = trained(
        FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(tmp_path / "base")))
    )
    fdp.save_pretrained(tmp_path / "fdp")
    fdp.eval()
    adapted = FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(tmp_path / "fdp")))
    assert all(torch.equal(v, fdp.state_dict()[k]) for k, v in adapted.state_dict().items())
    assert not any(p.requires_grad for p in adapted.model.base.parameters())
    with pytest.raises(ValueError, match="composition=blockwise"):
        FDPPolicy(
            tiny_config(
                priority="prop>vision,env-state", phase="residual", composition="output", base_path=str(tmp_path / "fdp")
            )
        )


@parser.wrap()
def parse_lerobot_train_flags(cfg: TrainPipelineConfig) -> TrainPipelineConfig:
    """lerobot-train's ``main`` up to its config: parse ``sys.argv`` (``--policy.path`` included), validate."""
    cfg.validate()
    return cfg


def test_fine_tuning_a_residual_checkpoint_through_policy_path_fails_before_training(tmp_path, tiny_dataset, monkeypatch):
    """lerobot-train --policy.path=<residual checkpoint> would load the checkpoint's processors with the
    new dataset's statistics for the frozen base: it fails building the policy (before the processors,
    the optimizer or any step), naming the route that keeps the base's statistics. The same checkpoint
    resumed (--config_path, no --policy.path: its saved statistics stay) builds."""
    torch.manual_seed(0)
    base_config = tiny_config(priority="prop>vision,env-state")
    FDPPolicy(base_config).save_pretrained(tmp_path / "base")
    make_fdp_pre_post_processors(base_config, _stats(0.0))[0].save_pretrained(tmp_path / "base")
    config = tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(tmp_path / "base"))
    FDPPolicy(config).save_pretrained(tmp_path / "fdp")
    make_fdp_pre_post_processors(config, _stats(3.0))[0].save_pretrained(tmp_path / "fdp")
    out = tmp_path / "out"
    monkeypatch.setattr(sys, "argv", [
        "lerobot-train", f"--policy.path={tmp_path / 'fdp'}", "--policy.push_to_hub=false", "--dataset.repo_id=local/tiny",
        f"--dataset.root={tiny_dataset}", f"--output_dir={out}", "--steps=1", "--batch_size=2", "--num_workers=0",
    ])
    cfg = parse_lerobot_train_flags()
    dataset = make_dataset(cfg)
    assert not torch.equal(torch.as_tensor(dataset.meta.stats["action"]["min"]), torch.full((3,), -1.0))  # other stats
    with pytest.raises(ValueError) as error:
        make_policy(cfg.policy, ds_meta=dataset.meta, rename_map=cfg.rename_map)
    message = str(error.value)
    assert f"--policy.path={tmp_path / 'fdp'} is an FDP residual checkpoint" in message
    assert (f"--policy.type=fdp --policy.phase=residual --policy.base_path={tmp_path / 'fdp'} "
            "'--policy.priority=prop>vision,env-state' --policy.composition=blockwise") in message
    assert not out.exists()

    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={tmp_path / 'fdp'}", "--resume=true"])
    resumed = make_policy(cfg.policy, ds_meta=dataset.meta)  # a resume keeps the saved statistics: allowed
    assert resumed.config.phase == "residual"


def test_every_state_dict_key_is_an_attribute_path_of_the_policy(tmp_path):
    """The checkpoint's keys (``base.``, ``residual.``, ...) name the policy's own tensors as attribute
    paths, as torch's distributed-checkpoint API (LeRobot main's save of a sharded policy) walks them."""
    import functools

    FDPPolicy(tiny_config(priority="prop>vision")).save_pretrained(tmp_path / "base")
    policy = FDPPolicy(tiny_config(priority="prop>vision", phase="residual", base_path=str(tmp_path / "base")))
    state = policy.state_dict(keep_vars=True)
    assert {key.split(".")[0] for key in state} == {"base", "residual", "constant_frames"}
    assert all(functools.reduce(getattr, key.split("."), policy) is tensor for key, tensor in state.items())
