"""Int8 CPU inference (``--policy.inference_quantization=int8``): applied when a policy is loaded for
inference, never in training or in saved weights."""

from __future__ import annotations

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config
from safetensors.torch import load_file
from torch import nn

from lerobot_fdp.policy import quantization
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

OBS_KEYS = ("observation.state", "observation.environment_state", "observation.images.top")
INT8_CHUNK_MAX_ATOL = 0.2  # int8 against float32 chunks from the same noise (width-32 nets here: 0.03-0.16)


def perturbed(policy: FDPPolicy, seed: int = 0) -> FDPPolicy:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=generator))
    return policy


def observations(batch_size: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    return {key: value for key, value in random_batch(batch_size=batch_size, seed=seed).items() if key in OBS_KEYS}


def initial_noise(batch_size: int = 2, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch_size, 16, ACTION_DIM, generator=torch.Generator().manual_seed(seed))


def chunk(policy: FDPPolicy) -> torch.Tensor:
    return policy.predict_action_chunk(observations(), noise=initial_noise())


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, object]:
    """Saved checkpoints of each method (weights perturbed), with inference_quantization=int8."""
    root = tmp_path_factory.mktemp("int8")
    torch.manual_seed(0)
    int8 = {"inference_quantization": "int8"}
    paths = {}
    perturbed(FDPPolicy(tiny_config(priority="prop,env-state,vision", **int8))).save_pretrained(root / "dp-dit")
    paths["dp-dit"] = root / "dp-dit"
    perturbed(FDPPolicy(tiny_config(priority="prop>vision,env-state", **int8))).save_pretrained(root / "base")
    for composition in ("blockwise", "output", "poco"):
        config = tiny_config(priority="prop>vision,env-state", phase="residual", composition=composition,
                             base_path=str(root / "base"), **int8)
        perturbed(FDPPolicy(config), seed=1).save_pretrained(root / composition)
        paths[composition] = root / composition
    perturbed(FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="cfg", **int8)), 2).save_pretrained(root / "cfg")
    paths["cfg"] = root / "cfg"
    perturbed(FDPPolicy(tiny_config(priority="prop>env-state>vision", **int8)), 3).save_pretrained(root / "chain0")
    level1 = tiny_config(priority="prop>env-state", phase="residual", base_path=str(root / "chain0"), **int8)
    perturbed(FDPPolicy(level1), 4).save_pretrained(root / "chain1")
    level2 = tiny_config(priority="prop>env-state>vision", phase="residual", base_path=str(root / "chain1"), **int8)
    perturbed(FDPPolicy(level2), 5).save_pretrained(root / "chained")
    paths["chained"] = root / "chained"
    return paths


def float32_twin(path) -> FDPPolicy:
    """The same checkpoint loaded with inference_quantization=none."""
    from lerobot.configs import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(path, cli_overrides=["--inference_quantization=none"])
    return FDPPolicy.from_pretrained(path, config=config)


@pytest.mark.parametrize("method", ["dp-dit", "blockwise", "output", "poco", "cfg", "chained"])
def test_an_inference_load_samples_with_int8_linears_close_to_float32(checkpoints, method):
    policy = FDPPolicy.from_pretrained(checkpoints[method])
    reference = float32_twin(checkpoints[method])
    assert policy.model.inference_weights is not None and reference.model.inference_weights is None
    int8_types = {type(m).__name__ for m in policy.model.inference_weights.modules.values()}
    assert int8_types == {"Linear"} and all(type(m) is not nn.Linear for m in policy.model.inference_weights.modules.values())
    assert set(policy.model.inference_weights.modules) == set(quantization.denoising_linears(policy.model, "base"))
    assert not any("encoder" in name or "tokenizer" in name for name in policy.model.inference_weights.modules)
    got, expected = chunk(policy), chunk(reference)
    difference = (got - expected).abs().max()
    print(f"{method}: max |int8 - float32| = {float(difference):.4f}")
    assert 0 < difference < INT8_CHUNK_MAX_ATOL  # int8 really ran, and stays close
    assert all(type(module) is nn.Linear for module in quantization.denoising_linears(policy.model).values())  # restored


def fired_linears(policy: FDPPolicy) -> set[str]:
    """Which float32 Linears of the denoising networks run while ``policy`` samples a chunk."""
    fired, hooks = set(), []
    for name, linear in quantization.denoising_linears(policy.model, "all").items():
        hooks.append(linear.register_forward_hook(lambda *_, name=name: fired.add(name)))
    try:
        chunk(policy)
    finally:
        for hook in hooks:
            hook.remove()
    return fired


@pytest.mark.parametrize("method", ["blockwise", "output", "poco", "chained"])
def test_int8_keeps_the_residuals_in_float32_unless_its_scope_is_all(checkpoints, method):
    """The default ``--policy.int8_scope=base`` rounds the base alone: every residual Linear (the frozen
    levels of a chain too) runs in float32 while the base's run in int8; ``all`` rounds them all."""
    from lerobot.configs import PreTrainedConfig

    policy = FDPPolicy.from_pretrained(checkpoints[method])
    assert policy.config.int8_scope == "base"
    linears = quantization.denoising_linears(policy.model, "all")
    residual = {name for name in linears if name.split(".")[0] in ("residual", "frozen_residuals")}
    assert residual and (method != "chained" or any(n.startswith("frozen_residuals.") for n in residual))
    assert set(policy.model.inference_weights.modules) == linears.keys() - residual
    assert fired_linears(policy) == residual  # the residual ran in float32, no base Linear did
    config = PreTrainedConfig.from_pretrained(checkpoints[method], cli_overrides=["--int8_scope=all"])
    everything = FDPPolicy.from_pretrained(checkpoints[method], config=config)
    assert set(everything.model.inference_weights.modules) == linears.keys() and fired_linears(everything) == set()
    assert not torch.equal(chunk(everything), chunk(policy))


def test_int8_changes_no_parameter_and_saving_after_inference_writes_the_float32_weights(checkpoints, tmp_path):
    path = checkpoints["blockwise"]
    policy = FDPPolicy.from_pretrained(path)
    chunk(policy)
    state = policy.state_dict()
    assert all(t.dtype in (torch.float32, torch.int64) for t in state.values())
    policy.save_pretrained(tmp_path / "again")
    original, saved = load_file(path / "model.safetensors"), load_file(tmp_path / "again" / "model.safetensors")
    assert original.keys() == saved.keys()
    assert all(saved[key].dtype == original[key].dtype and torch.equal(saved[key], original[key]) for key in original)


def test_training_never_uses_int8(checkpoints):
    """A fresh policy (lerobot-train) and a load with dataset statistics (a training run) sample in
    float32 bit for bit, in eval mode too."""
    path = checkpoints["dp-dit"]
    reference = float32_twin(path)
    stats = {"observation.state": {"mean": torch.zeros(5), "std": torch.ones(5)}}
    fine_tuned = FDPPolicy.from_pretrained(path, dataset_stats=stats, training_state=False)
    assert fine_tuned.model.inference_weights is None
    assert torch.equal(chunk(fine_tuned), chunk(reference))
    assert FDPPolicy(tiny_config(inference_quantization="int8")).model.inference_weights is None
    loaded = FDPPolicy.from_pretrained(path)
    loaded.train()
    with torch.no_grad():  # train mode samples with the float32 weights too
        obs = loaded.prepare_observations(observations())
        trained_mode = loaded.model.sample(obs, initial_noise())
        reference.train()
        assert torch.equal(trained_mode, reference.model.sample(reference.prepare_observations(observations()), initial_noise()))


def test_the_int8_copies_follow_the_float32_weights(checkpoints):
    """After ``load_state_dict`` (or an optimizer step) the next chunk is quantised from the new weights."""
    loaded = FDPPolicy.from_pretrained(checkpoints["blockwise"])
    other = float32_twin(checkpoints["blockwise"])
    before = chunk(loaded)
    perturbed(other, seed=9)
    loaded.load_state_dict(other.state_dict())
    other.model.inference_weights = quantization.Int8Inference(other.model)
    after = chunk(loaded)
    assert not torch.equal(after, before) and torch.equal(after, chunk(other))


def test_the_modules_are_restored_when_sampling_fails(checkpoints):
    policy = FDPPolicy.from_pretrained(checkpoints["dp-dit"])

    def failing(*args, **kwargs):
        raise RuntimeError("boom")

    policy.model.noise = failing
    with pytest.raises(RuntimeError, match="boom"):
        chunk(policy)
    assert all(type(module) is nn.Linear for module in quantization.denoising_linears(policy.model).values())


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"inference_quantization": "int4"}, r"--policy.inference_quantization='int4' is not one of none, int8"),
        ({"inference_quantization": "int8", "int8_scope": "residual"}, r"--policy.int8_scope='residual' is not one of base, all"),
        ({"inference_quantization": "int8", "dtype": "bfloat16"}, r"int8 runs with --policy.dtype=float32"),
        ({"inference_quantization": "int8", "compile_model": True}, r"set --policy.compile_model=false"),
    ],
)
def test_bad_quantization_settings_fail_at_config_parse_naming_the_flag(overrides, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**overrides)


def test_int8_on_a_gpu_fails_naming_the_flag():
    """LeRobot moves an unavailable device to the CPU before FDP's checks, so on a machine with a GPU
    ``--policy.device=cuda`` reaches this check (and on this CPU-only one it cannot)."""
    with pytest.raises(ValueError, match=r"int8 runs on a CPU only \(--policy.device=cuda\); use --policy."):
        quantization.check_int8_settings("cuda", "float32", False)


def test_a_cpu_without_int8_kernels_fails_at_load_naming_the_flag(checkpoints, monkeypatch):
    def no_kernel(linear):
        raise RuntimeError("Didn't find engine for operation quantized::linear_prepack NoQEngine")

    monkeypatch.setattr(quantization, "int8_linear", no_kernel)
    with pytest.raises(ValueError, match=r"--policy.inference_quantization=int8: PyTorch's int8 Linear kernel"):
        FDPPolicy.from_pretrained(checkpoints["dp-dit"])
