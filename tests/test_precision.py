"""Mixed precision (``--policy.dtype``, LeRobot's ``use_amp``) and the fast sampling path."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config
from diffusers.training_utils import EMAModel

from lerobot_fdp.policy.modeling_fdp import FDPPolicy

OBS_KEYS = ("observation.state", "observation.environment_state", "observation.images.top")
# Every phase and composition; low-dimensional (bf16 is emulated on CPUs without AMX or
# AVX-512-BF16, so ResNets in bf16 are slow there), and once with the camera.
PHASES = [
    dict(priority="prop,env-state"),
    dict(priority="prop>env-state", phase="cfg"),
    dict(priority="prop>env-state", phase="residual", composition="blockwise", zero_layer="conv"),
    dict(priority="prop>env-state", phase="residual", composition="blockwise", zero_layer="linear"),
    dict(priority="prop>env-state", phase="residual", composition="output"),
    dict(priority="prop>env-state", phase="residual", composition="poco"),
    dict(priority="prop>vision,env-state", phase="residual", composition="blockwise", zero_layer="conv"),
    dict(priority="prop,vision"),
]


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    """Base checkpoints for both priorities used here (the base reads ``prop`` only in both)."""
    root = tmp_path_factory.mktemp("bases")
    for priority in ("prop>env-state", "prop>vision,env-state"):
        torch.manual_seed(0)
        FDPPolicy(tiny_config(priority=priority)).save_pretrained(root / priority)
    return root


def make(base_dir, dtype: str, **kwargs) -> FDPPolicy:
    if kwargs.get("phase") == "residual":
        kwargs["base_path"] = str(base_dir / kwargs["priority"])
    torch.manual_seed(0)
    return FDPPolicy(tiny_config(dtype=dtype, **kwargs))


def observations(seed: int = 9) -> dict:
    return {key: value for key, value in random_batch(seed=seed).items() if key in OBS_KEYS}


def test_use_amp_selects_bfloat16_on_the_cpu_and_float16_on_the_cpu_is_refused():
    assert tiny_config(use_amp=True).dtype == "bfloat16"
    assert tiny_config().dtype == "float32"
    with pytest.raises(ValueError, match=r"--policy\.dtype=float16 runs on CUDA only"):
        tiny_config(dtype="float16")
    with pytest.raises(ValueError, match=r"--policy\.dtype='bf16' is not one of float32, bfloat16, float16"):
        tiny_config(dtype="bf16")


@pytest.mark.parametrize("kwargs", PHASES, ids=lambda k: "-".join(str(v) for v in k.values()))
def test_bf16_training_keeps_float32_weights_ema_and_optimizer_state_and_a_finite_loss(base_dir, kwargs):
    policy = make(base_dir, "bfloat16", **kwargs)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    policy.train()
    for step in range(3):
        loss, _ = policy.forward(random_batch(batch_size=2, seed=step))
        assert loss.dtype == torch.float32 and torch.isfinite(loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    assert {p.dtype for p in policy.parameters()} == {torch.float32}
    assert {p.dtype for p in policy.lifecycle.ema.shadow_params} == {torch.float32}
    assert {v.dtype for state in optimizer.state.values() for v in state.values() if v.ndim} == {torch.float32}
    policy.eval()
    chunk = policy.predict_action_chunk(observations())
    assert chunk.dtype == torch.float32 and torch.isfinite(chunk).all()


def test_the_frozen_base_stays_bit_identical_through_bf16_residual_training(base_dir):
    policy = make(base_dir, "bfloat16", priority="prop>env-state", phase="residual")
    before = copy.deepcopy(policy.model.base.state_dict())
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    policy.train()
    for step in range(3):
        loss, _ = policy.forward(random_batch(seed=step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert all(torch.equal(before[k], v) for k, v in policy.model.base.state_dict().items())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.model.residual.parameters())


# The tolerance a bf16 chunk holds against fp32's for the same weights and noise (actions live in
# [-1, 1]; bf16 keeps ~3 significant digits, through 8 DDIM steps): mean and largest |difference|.
BF16_CHUNK_MEAN_ATOL, BF16_CHUNK_MAX_ATOL = 0.02, 0.1


@pytest.mark.parametrize("kwargs", [PHASES[0], PHASES[1], PHASES[2], PHASES[-1]], ids=["dp-dit", "cfg", "fdp-blockwise", "dp-dit-camera"])
def test_a_bf16_chunk_is_within_tolerance_of_the_fp32_chunk(base_dir, kwargs):
    fp32 = make(base_dir, "float32", **kwargs).eval()
    bf16 = make(base_dir, "bfloat16", **kwargs).eval()
    with torch.no_grad():  # a trained residual, so that the composition matters
        for p in (*fp32.parameters(), *bf16.parameters()):
            torch.manual_seed(p.numel())
            p.add_(0.05 * torch.randn_like(p))
    noise = torch.randn(4, 16, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    expected = fp32.predict_action_chunk(observations(), noise=noise)
    got = bf16.predict_action_chunk(observations(), noise=noise)
    assert got.dtype == torch.float32
    difference = (got - expected).abs()
    assert difference.mean() < BF16_CHUNK_MEAN_ATOL and difference.max() < BF16_CHUNK_MAX_ATOL, difference
    assert not torch.equal(got, expected)  # bf16 really ran


def casts(policy: FDPPolicy, noise: torch.Tensor) -> tuple[torch.Tensor, int]:
    """A chunk and the number of dtype casts (``aten::_to_copy``) sampling it ran."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], acc_events=True) as profile:
        chunk = policy.predict_action_chunk(observations(), noise=noise)
    return chunk, sum(event.count for event in profile.key_averages() if event.key == "aten::_to_copy")


@pytest.mark.parametrize("kwargs", [PHASES[1], PHASES[2], PHASES[4], PHASES[5], PHASES[-1]],
                         ids=["cfg", "fdp-blockwise", "fdp-output", "poco", "dp-dit-camera"])
def test_an_inference_load_stores_bf16_weights_once_and_samples_autocasts_chunk_bit_for_bit(base_dir, tmp_path, kwargs):
    """``--policy.dtype=bfloat16`` at lerobot-eval: the Linear and convolution weights are stored in bf16
    once (``ReducedPrecisionWeights``), not cast at every call; the chunk is autocast's over the float32
    weights, bit for bit, and the float32 parameters are untouched."""
    from lerobot_fdp.policy.inference_weights import REDUCED_PRECISION_LAYERS, ReducedPrecisionWeights

    trained = make(base_dir, "bfloat16", **kwargs)
    with torch.no_grad():  # a trained residual, so that the composition matters
        for p in trained.parameters():
            torch.manual_seed(p.numel())
            p.add_(0.05 * torch.randn_like(p))
    trained.save_pretrained(tmp_path)
    loaded = FDPPolicy.from_pretrained(tmp_path)
    copies = loaded.model.inference_weights
    assert isinstance(copies, ReducedPrecisionWeights) and FDPPolicy(loaded.config).model.inference_weights is None
    layers = {name for name, m in loaded.model.named_modules() if type(m) in REDUCED_PRECISION_LAYERS}
    assert set(copies.modules) == layers and len(layers) > 10
    assert {p.dtype for m in copies.modules.values() for p in m.parameters()} == {torch.bfloat16}
    built = copies.modules
    noise = torch.randn(4, 16, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        stored, stored_casts = casts(loaded, noise)
        loaded.model.inference_weights = None
        cast, cast_casts = casts(loaded, noise)
    assert torch.equal(stored, cast) and stored.dtype == torch.float32
    tensors = sum(1 for m in built.values() for _ in m.parameters())  # each run at least once per chunk
    assert cast_casts - stored_casts >= tensors, (cast_casts, stored_casts, tensors)  # the weights' casts are gone
    assert {p.dtype for p in loaded.parameters()} == {torch.float32}
    assert not any(loaded.model.get_submodule(name) is built[name] for name in built)  # the originals restored
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in loaded.state_dict().items())
    loaded.model.inference_weights = copies
    with torch.no_grad():
        assert torch.equal(loaded.predict_action_chunk(observations(), noise=noise), stored)
        assert all(copies.modules[name] is built[name] for name in built)  # the weights did not change: kept
        for p in loaded.parameters():  # an in-place change (an optimizer step): the next chunk rebuilds them
            p.mul_(1.5)
        moved = loaded.predict_action_chunk(observations(), noise=noise)
        loaded.model.inference_weights = None
        assert not torch.equal(moved, stored) and torch.equal(moved, loaded.predict_action_chunk(observations(), noise=noise))


@pytest.mark.parametrize("kwargs", [PHASES[0], PHASES[1], PHASES[4]], ids=["dp-dit", "cfg", "fdp-output"])
def test_modulations_computed_for_all_ddim_steps_at_once_match_per_step(base_dir, kwargs):
    policy = make(base_dir, "float32", **kwargs).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
        context = policy.model.encode(policy.prepare_observations(observations()))
        x = torch.randn(4, 16, ACTION_DIM)
        for t, modulations in zip(policy.model.sampler.timesteps, policy.model.step_modulations(context), strict=True):
            timesteps = torch.full((4,), int(t))
            per_step = policy.model.noise(x, timesteps, context)
            ahead = policy.model.noise(x, timesteps, context, modulations)
            torch.testing.assert_close(ahead, per_step, rtol=0, atol=1e-5)


@pytest.mark.slow  # torch.compile builds C++ kernels: ~20 s on 2 cores
def test_the_compiled_denoising_step_matches_the_eager_one(base_dir):
    kwargs = dict(priority="prop>env-state", phase="residual")
    eager = make(base_dir, "float32", **kwargs).eval()
    compiled = make(base_dir, "float32", compile_model=True, **kwargs).eval()
    with torch.no_grad():
        for p, q in zip(eager.parameters(), compiled.parameters(), strict=True):
            p.add_(0.05 * torch.randn_like(p))
            q.copy_(p)
    noise = torch.randn(4, 16, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    expected = eager.predict_action_chunk(observations(), noise=noise)
    torch.testing.assert_close(compiled.predict_action_chunk(observations(), noise=noise), expected, rtol=0, atol=1e-4)
    assert compiled.model._compiled_noise is not None and eager.model._compiled_noise is None


def test_the_ema_is_diffusers_own():
    """The EMA shadow is diffusers' ``EMAModel``: float32 copies of the trainable parameters."""
    policy = FDPPolicy(tiny_config(priority="prop,env-state", dtype="bfloat16"))
    policy.update()
    assert isinstance(policy.lifecycle.ema, EMAModel)


def test_a_setting_measured_slower_than_float32_on_this_cpu_is_warned_of_at_load(monkeypatch, caplog):
    """bf16 on a CPU without native bf16 units, or int8 without fast kernels, is a slow path: the policy
    says so at load, naming the flag and the measured ratio (issue 62's bad input)."""
    import logging

    from lerobot_fdp.policy import cpu_speed

    monkeypatch.setattr(cpu_speed, "measured_slowdown", lambda setting: {"bfloat16": 3.25, "int8": 1.05}[setting])
    with caplog.at_level(logging.WARNING, logger=cpu_speed.__name__):
        FDPPolicy(tiny_config(priority="prop,env-state", dtype="bfloat16"))
        cpu_speed.warn_of_slow_settings("cpu", "float32", "int8")  # int8 measured as fast: no warning
        cpu_speed.warn_of_slow_settings("cuda", "bfloat16", "none")  # off the CPU: nothing measured
    warnings = [record.getMessage() for record in caplog.records if record.name == cpu_speed.__name__]
    assert len(warnings) == 1
    assert warnings[0].startswith("--policy.dtype=bfloat16 measured 3.2x slower than float32 on this CPU")
    assert "Use --policy.dtype=float32" in warnings[0]


@pytest.mark.skipif(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
                    or torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"),
                    reason="an x86 CPU without native bf16 units emulates bf16")
def test_bf16_is_measured_slower_than_float32_on_an_x86_cpu_without_bf16_units():
    from lerobot_fdp.policy import cpu_speed

    assert cpu_speed.measured_slowdown("bfloat16") > 1.0
