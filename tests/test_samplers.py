"""Few-step samplers (``--policy.sampler=ddim|dpm_solver|unipc``) over the same trained model."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config
from diffusers import DDIMScheduler
from lerobot.configs import PreTrainedConfig, RTCAttentionSchedule
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.samplers import SAMPLERS, DPMSolverChunkScheduler, UniPCChunkScheduler, make_sampler

OBS_KEYS = ("observation.state", "observation.environment_state", "observation.images.top")
MULTISTEP = ("dpm_solver", "unipc")
MU, SIGMA = 0.3, 0.2  # the Gaussian target: every action dimension ~ N(MU, SIGMA^2)


def perturbed(policy: FDPPolicy, seed: int = 0, scale: float = 0.05) -> FDPPolicy:
    """Non-trivial weights everywhere (zero layers included), in eval mode."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(scale * torch.randn(p.shape, generator=generator))
    return policy.eval()


def observations(batch_size: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    return {key: value for key, value in random_batch(batch_size=batch_size, seed=seed).items() if key in OBS_KEYS}


def initial_noise(batch_size: int = 2, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch_size, 16, ACTION_DIM, generator=torch.Generator().manual_seed(seed))


def with_sampler(policy: FDPPolicy, sampler: str, steps: int) -> FDPPolicy:
    policy.config.sampler, policy.config.num_inference_steps = sampler, steps
    policy.model.sampler = make_sampler(sampler, policy.model.noise_scheduler, steps)
    return policy


@pytest.fixture(scope="module")
def policies(tmp_path_factory) -> dict[str, FDPPolicy]:
    """One policy of each method (DP-DiT, FDP block-wise / output, PoCo, CFG, a chained block-wise
    prop>env-state>vision), weights perturbed, in eval mode."""
    root = tmp_path_factory.mktemp("samplers")
    torch.manual_seed(0)
    made = {"dp-dit": perturbed(FDPPolicy(tiny_config(priority="prop,env-state,vision")))}
    base = perturbed(FDPPolicy(tiny_config(priority="prop>vision,env-state")))
    base.save_pretrained(root / "base")
    for composition in ("blockwise", "output", "poco"):
        config = tiny_config(priority="prop>vision,env-state", phase="residual", composition=composition,
                             base_path=str(root / "base"))
        made[composition] = perturbed(FDPPolicy(config), seed=1)
    made["cfg"] = perturbed(FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="cfg")), seed=2)
    chain = perturbed(FDPPolicy(tiny_config(priority="prop>env-state>vision")), seed=3)
    chain.save_pretrained(root / "chain0")
    level1 = FDPPolicy(tiny_config(priority="prop>env-state", phase="residual", base_path=str(root / "chain0")))
    perturbed(level1, seed=4).save_pretrained(root / "chain1")
    level2 = FDPPolicy(tiny_config(priority="prop>env-state>vision", phase="residual", base_path=str(root / "chain1")))
    made["chained"] = perturbed(level2, seed=5)
    return made


def test_ddim_is_todays_scheduler(policies):
    """The default builds the DDIM scheduler as FDP always has, and its chunk is the plain DDIM loop's
    over that scheduler (to float rounding: ``_sample`` batches the AdaLN modulations of all steps)."""
    for name in ("dp-dit", "blockwise"):
        policy = policies[name]
        assert policy.config.sampler == "ddim"
        expected_scheduler = DDIMScheduler.from_config(policy.model.noise_scheduler.config)
        expected_scheduler.set_timesteps(policy.config.num_inference_steps)
        assert type(policy.model.sampler) is DDIMScheduler
        assert dict(policy.model.sampler.config) == dict(expected_scheduler.config)
        assert torch.equal(policy.model.sampler.timesteps, expected_scheduler.timesteps)
        with torch.no_grad():
            obs = policy.prepare_observations(observations())
            context = policy.model.encode(obs)
            x = initial_noise()
            for t in expected_scheduler.timesteps:  # the loop as it was, without per-chunk modulations
                eps = policy.model.noise(x, torch.full((2,), int(t)), context)
                x = expected_scheduler.step(eps, t, x).prev_sample
            got = policy.model.sample(obs, initial_noise())
        torch.testing.assert_close(got, x, rtol=0, atol=1e-5)


def test_the_ddim_chunk_matches_the_golden_chunk_of_the_previous_code(policies):
    """A chunk of the block-wise policy against the one the code before ``--policy.sampler`` sampled
    from the same weights and noise, with today's scheduler object and calls (``_sample`` as it was)."""
    policy = policies["blockwise"]
    scheduler = DDIMScheduler.from_config(policy.model.noise_scheduler.config)
    scheduler.set_timesteps(policy.config.num_inference_steps)
    with torch.no_grad():
        obs = policy.prepare_observations(observations())
        context = policy.model.encode(obs)
        modulations = policy.model.step_modulations(context)
        x = initial_noise()
        for t, step in zip(scheduler.timesteps, modulations, strict=True):
            eps = policy.model.noise(x, torch.full((2,), int(t)), context, step).float()
            x = scheduler.step(eps, t, x).prev_sample
        assert torch.equal(policy.model.sample(obs, initial_noise()), x)


def gaussian_noise_prediction(policy: FDPPolicy, error: float = 0.0, mu: float = MU, sigma: float = SIGMA):
    """The exact noise prediction of a Gaussian target, x0 ~ N(mu, sigma^2) per dimension:
    ``E[eps | x_t] = sqrt(1 - a) (x_t - sqrt(a) mu) / (a sigma^2 + 1 - a)``, plus a smooth error of
    amplitude ``error`` (a trained network's is not exact)."""
    alphas_cumprod = policy.model.noise_scheduler.alphas_cumprod

    def predicted_noise(x, timesteps, context, modulations=None, residual_weight=None):
        a = alphas_cumprod[timesteps].view(-1, 1, 1)
        exact = (1 - a).sqrt() * (x - a.sqrt() * mu) / (a * sigma**2 + 1 - a)
        return exact + error * torch.sin(7 * x + timesteps.view(-1, 1, 1).float())

    return predicted_noise


def gaussian_chunks(sampler: str, steps: int, error: float = 0.0, mu: float = MU, sigma: float = SIGMA) -> torch.Tensor:
    """64 chunks sampled by ``_sample`` over the Gaussian target's noise prediction."""
    policy = FDPPolicy(tiny_config(priority="prop,env-state", sampler=sampler, num_inference_steps=steps)).eval()
    policy.model.noise = gaussian_noise_prediction(policy, error, mu, sigma)
    obs = policy.prepare_observations(observations(batch_size=64))
    with torch.no_grad():
        first = policy.model.sample(obs, initial_noise(64))
        assert torch.equal(policy.model.sample(obs, initial_noise(64)), first)  # a multistep restarts each chunk
    return first


@pytest.mark.parametrize("error", [0.0, 0.01], ids=["exact", "inexact"])
@pytest.mark.parametrize("sampler", MULTISTEP)
def test_few_multistep_steps_land_close_to_a_100_step_ddim_chunk(sampler, error):
    """Over the noise prediction of a Gaussian target (exact, or with an error of 0.01), 4 and 8 steps
    of DPM-Solver++ / UniPC stay within 0.1 of the exact 100-step DDIM chunk from the same noise (4
    DDIM steps: 0.34 away; starting at t = 99, 4 DPM-Solver++ steps were 0.23 away with the error)
    and keep the target's spread."""
    reference = gaussian_chunks("ddim", 100)
    assert abs(reference.std() - SIGMA) < 0.02
    for steps in (4, 8):
        ddim_error = (gaussian_chunks("ddim", steps, error) - reference).abs().max()
        chunks = gaussian_chunks(sampler, steps, error)
        distance = (chunks - reference).abs().max()
        assert torch.isfinite(chunks).all()
        assert distance < 0.1 and distance < ddim_error / 2, (steps, float(distance), float(ddim_error))
        assert abs(chunks.std() - SIGMA) < 0.03 and abs(chunks.mean() - MU) < 0.02


@pytest.mark.parametrize(("mu", "sigma"), [(1.2, 0.3), (2.0, 1.0)])
def test_every_sampler_clips_as_ddim_so_many_steps_reach_many_step_ddim(mu, sigma):
    """A target mostly outside [-1, 1] (x0 ~ N(mu, sigma^2), with a noise-prediction error of 0.01), so
    that DDIM clips over a quarter of the clean-chunk estimates on its path (28% and 50%): 100 DPM-Solver++ / UniPC steps end within 0.05 of 100 DDIM
    steps from the same noise, and their first-order step is DDIM's exactly. (Re-deriving the noise from
    the clipped x0 for them alone, as before, ended 0.49 and 1.6 away.)"""
    policy = with_sampler(FDPPolicy(tiny_config(priority="prop,env-state")).eval(), "ddim", 100)
    predicted_noise = gaussian_noise_prediction(policy, 0.01, mu, sigma)
    x, outside = initial_noise(64), []
    for t in policy.model.sampler.timesteps:  # how often DDIM clips on its path
        eps = predicted_noise(x, torch.full((64,), int(t)), None)
        a = policy.model.sampler.alphas_cumprod[int(t)]
        outside.append(float((((x - (1 - a).sqrt() * eps) / a.sqrt()).abs() > 1).float().mean()))
        x = policy.model.sampler.step(eps, t, x).prev_sample
    assert sum(outside) / len(outside) > 0.25  # of the estimates, over the steps
    reference = gaussian_chunks("ddim", 100, 0.01, mu, sigma)
    for sampler in MULTISTEP:
        distance = float((gaussian_chunks(sampler, 100, 0.01, mu, sigma) - reference).abs().max())
        assert distance < 0.05, (sampler, distance)
    # One first-order DPM-Solver++ step from the same sample and noise prediction is DDIM's step.
    ddim, dpm = make_sampler("ddim", policy.model.noise_scheduler, 100), make_sampler("dpm_solver", policy.model.noise_scheduler, 100)
    dpm.register_to_config(solver_order=1)
    x = 3 * initial_noise(8)
    eps = predicted_noise(x, torch.full((8,), 99), None)
    torch.testing.assert_close(dpm.step(eps, 99, x).prev_sample, ddim.step(eps, 99, x).prev_sample, rtol=0, atol=1e-4)


@pytest.mark.parametrize("sampler", SAMPLERS)
@pytest.mark.parametrize("method", ["dp-dit", "blockwise", "output", "poco", "cfg", "chained"])
def test_every_method_samples_with_every_sampler(policies, method, sampler):
    """Finite chunks of the right shape, the same for the same noise, from each method and sampler;
    the multistep samplers' steps follow ``sampler.timesteps`` (one network call each)."""
    policy = with_sampler(policies[method], sampler, 4)
    calls = []
    handle = policy.model.base.register_forward_hook(lambda *_: calls.append(1))
    try:
        chunk = policy.predict_action_chunk(observations(), noise=initial_noise())
    finally:
        handle.remove()
    assert chunk.shape == (2, policy.config.n_action_steps, ACTION_DIM) and torch.isfinite(chunk).all()
    assert len(calls) == 4 and len(policy.model.sampler.timesteps) == 4
    assert torch.equal(policy.predict_action_chunk(observations(), noise=initial_noise()), chunk)
    assert chunk.abs().max() <= 1.0 + 1e-5  # every sampler clips x0 to clip_sample_range
    with_sampler(policy, "ddim", 8)


@pytest.mark.parametrize("sampler", SAMPLERS)
@pytest.mark.parametrize("method", ["blockwise", "output"])
def test_real_time_chunking_inpaints_with_every_sampler(policies, method, sampler):
    """With each sampler, the committed actions of a chunk equal the previous chunk's left-over (every
    sampler ends on the clean chunk) and the guided window moves towards it."""
    policy = with_sampler(policies[method], sampler, 4)
    policy.config.rtc_config = RTCConfig(execution_horizon=6, prefix_attention_schedule=RTCAttentionSchedule.LINEAR)
    try:
        frame = {key: value[:, -1] for key, value in observations(1, seed=4).items()}
        previous = policy.predict_action_chunk({k: v[:, -1] for k, v in observations(1, seed=5).items()},
                                               noise=initial_noise(1, seed=7))[0]
        left_over = previous[2:]
        plain = policy.predict_action_chunk(frame, noise=initial_noise(1))[0]
        guided = policy.predict_action_chunk(frame, noise=initial_noise(1), inference_delay=3,
                                             prev_chunk_left_over=left_over)[0]
        assert (plain[:3] - left_over[:3]).abs().max() > 0.1
        assert (guided[:3] - left_over[:3]).abs().max() <= 1e-5
        assert (guided[:5] - left_over[:5]).norm() < 0.7 * (plain[:5] - left_over[:5]).norm()
    finally:
        policy.config.rtc_config = None
        with_sampler(policy, "ddim", 8)


def test_the_sampler_is_saved_with_the_checkpoint_and_overridable_at_load(tmp_path):
    """Saved in config.json; ``--policy.sampler`` / ``--policy.num_inference_steps`` given with
    ``--policy.path`` (how lerobot-eval and lerobot-rollout parse them) replace the saved ones."""
    policy = FDPPolicy(tiny_config(sampler="unipc", num_inference_steps=4))
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert (saved["sampler"], saved["num_inference_steps"]) == ("unipc", 4)
    loaded = FDPPolicy.from_pretrained(tmp_path)
    assert type(loaded.model.sampler) is UniPCChunkScheduler and len(loaded.model.sampler.timesteps) == 4
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--sampler=dpm_solver", "--num_inference_steps=2"])
    overridden = FDPPolicy.from_pretrained(tmp_path, config=config)
    assert type(overridden.model.sampler) is DPMSolverChunkScheduler
    assert overridden.model.sampler.timesteps.tolist() == [89, 0]
    with pytest.raises(Exception, match="FDPConfig"):  # draccus wraps the ValueError (logged: see below)
        PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--sampler=euler"])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"sampler": "euler"}, r"--policy.sampler='euler' is not one of ddim, dpm_solver, unipc"),
        ({"num_inference_steps": 0}, r"--policy.num_inference_steps=0 must be an integer >= 1"),
        ({"num_inference_steps": 101}, r"--policy.num_inference_steps=101 must be at most num_train_timesteps=100"),
        ({"sampler": "unipc", "num_inference_steps": 101}, r"num_inference_steps=101 must be at most"),
    ],
)
def test_bad_sampler_settings_fail_at_config_parse_naming_the_flag(overrides, message, caplog):
    with pytest.raises(ValueError, match=message):
        tiny_config(**overrides)
    assert any("--policy." in record.getMessage() for record in caplog.records)  # logged too: draccus drops it


def test_more_steps_than_the_bases_training_timesteps_fail_when_the_residual_is_built(tmp_path):
    """A residual phase takes num_train_timesteps from its base: the bound is checked once it is known."""
    FDPPolicy(tiny_config(priority="prop>vision", num_train_timesteps=20)).save_pretrained(tmp_path / "base")
    config = tiny_config(priority="prop>vision", phase="residual", base_path=str(tmp_path / "base"), num_inference_steps=30)
    with pytest.raises(ValueError, match=r"--policy.num_inference_steps=30 must be at most num_train_timesteps=20"):
        FDPPolicy(config)


@pytest.mark.slow  # lerobot-eval in a subprocess, one short Metaworld episode
def test_lerobot_eval_takes_the_sampler_and_int8_flags_over_a_saved_checkpoint(tmp_path):
    """A checkpoint saved with DDIM 8 and float32, evaluated by ``lerobot-eval --policy.path=...`` with
    ``--policy.sampler=unipc --policy.num_inference_steps=2 --policy.inference_quantization=int8``:
    the episode runs with UniPC 2 and int8 Linears."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from lerobot.configs.types import FeatureType
    from lerobot.envs import EnvConfig, env_to_policy_features
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_fdp  # noqa: F401  (registers the fdp_metaworld env type)

    env = EnvConfig.get_choice_class("fdp_metaworld")(task="reach-v3", episode_length=6)
    features = env_to_policy_features(env)
    outputs = {key: f for key, f in features.items() if f.type is FeatureType.ACTION}
    inputs = {key: f for key, f in features.items() if key not in outputs}
    policy = FDPPolicy(tiny_config(input_features=inputs, output_features=outputs, priority="prop>env-state",
                                   n_action_steps=4))
    policy.save_pretrained(tmp_path / "policy")
    stats = {key: {"min": -torch.ones(f.shape), "max": torch.ones(f.shape), "mean": torch.zeros(f.shape),
                   "std": torch.ones(f.shape)} for key, f in features.items()}
    for processor in make_pre_post_processors(policy.config, dataset_stats=stats):
        processor.save_pretrained(tmp_path / "policy")
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={tmp_path / 'policy'}",
         "--policy.device=cpu", "--policy.sampler=unipc", "--policy.num_inference_steps=2",
         "--policy.inference_quantization=int8", "--env.type=fdp_metaworld", "--env.task=reach-v3",
         "--env.episode_length=6", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}"],
        capture_output=True, text=True, timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"},
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    assert "'sampler': 'unipc'" in output and "'num_inference_steps': 2" in output
    assert "FDP: int8 inference (--policy.inference_quantization=int8, --policy.int8_scope=base)" in output
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
