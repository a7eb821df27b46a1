"""Behaviour of FDPPolicy on tiny configs: shapes, learning, factorisation, composition, sampling."""

from __future__ import annotations

import pytest
import torch
from conftest import ACTION_DIM, IMAGE_SHAPE, random_batch, tiny_config
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.draws import validation_draws

OBS_KEYS = ("observation.state", "observation.environment_state", "observation.images.top")


def observations(batch):
    return {key: batch[key] for key in OBS_KEYS}


def save_base(tmp_path, **config):
    """A base-phase policy saved like lerobot-train does; returns (policy, checkpoint dir)."""
    torch.manual_seed(0)
    base = FDPPolicy(tiny_config(priority="prop>vision,env-state", **config))
    # Non-trivial weights everywhere so that "unchanged" really means something.
    with torch.no_grad():
        for p in base.parameters():
            p.add_(0.01 * torch.randn_like(p))
    base.save_pretrained(tmp_path / "base")
    return base, tmp_path / "base"


def residual_policy(base_dir, **config):
    return FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="residual", base_path=str(base_dir), **config))


def test_forward_and_chunk_shapes():
    policy = FDPPolicy(tiny_config())
    loss, _ = policy.forward(random_batch())
    assert loss.shape == () and loss.item() > 0
    per_sample, _ = policy.forward(random_batch(), reduction="none")
    assert per_sample.shape == (4,)
    policy.eval()
    chunk = policy.predict_action_chunk(observations(random_batch()))
    assert chunk.shape == (4, policy.config.n_action_steps, ACTION_DIM)


def test_base_loss_falls_on_a_fixed_batch():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop,env-state"))
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    batch = random_batch(batch_size=16)

    def mean_loss():
        torch.manual_seed(1)
        return sum(policy.forward(batch)[0].item() for _ in range(10)) / 10

    before = mean_loss()
    for _ in range(150):
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert mean_loss() < 0.5 * before


def test_validation_scores_every_round_on_the_same_draws():
    """Held-out loss (eval mode) uses fixed noise and evenly spread timesteps: two rounds of the same
    weights give the identical loss, while training-mode losses are fresh draws."""
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop,env-state"))
    batches = [random_batch(batch_size=8, seed=seed) for seed in (1, 2)]

    def validation_round():
        policy.eval()
        losses = [policy.forward(batch)[0] for batch in batches]
        policy.train()  # closes the round
        return losses, policy.lifecycle.validation.last

    first_losses, first = validation_round()
    torch.manual_seed(123)  # the global RNG must not matter
    second_losses, second = validation_round()
    assert first == second and all(torch.equal(a, b) for a, b in zip(first_losses, second_losses, strict=True))
    assert not torch.equal(first_losses[0], first_losses[1])  # batches get different draws
    assert policy.forward(batches[0])[0].item() != first_losses[0].item()  # training mode: random draws
    noise, timesteps, _ = validation_draws(batches[0]["action"], 96, None, batch_index=0)
    assert noise.shape == batches[0]["action"].shape
    assert sorted((timesteps // 12).tolist()) == list(range(8))  # one timestep in each eighth of the schedule


def test_base_ignores_deprioritized_modalities():
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state")).eval()
    obs = observations(random_batch())
    shifted = dict(obs)
    shifted["observation.images.top"] = torch.rand_like(obs["observation.images.top"])
    shifted["observation.environment_state"] = obs["observation.environment_state"] + 5.0
    noise = torch.randn(4, policy.config.horizon, ACTION_DIM)
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), policy.predict_action_chunk(shifted, noise=noise))
    moved = dict(obs)
    moved["observation.state"] = obs["observation.state"] + 1.0
    assert not torch.equal(policy.predict_action_chunk(obs, noise=noise), policy.predict_action_chunk(moved, noise=noise))


def test_a_feature_named_in_no_group_is_never_read(tmp_path):
    """The vision benchmark's datasets also hold the object state; `prop>vision` must not see it, in
    the base or the residual, and a batch without it is accepted."""
    torch.manual_seed(0)
    base = FDPPolicy(tiny_config(priority="prop>vision"))
    base.save_pretrained(tmp_path / "base")
    fdp = FDPPolicy(tiny_config(priority="prop>vision", phase="residual", base_path=str(tmp_path / "base")))
    with torch.no_grad():  # a live residual: its zero layers no longer hide anything
        for p in fdp.model.residual.parameters():
            p.add_(0.01 * torch.randn_like(p))
    fdp.eval()
    obs = observations(random_batch())
    noise = torch.randn(4, fdp.config.horizon, ACTION_DIM)
    reference = fdp.predict_action_chunk(obs, noise=noise)
    shifted = dict(obs, **{"observation.environment_state": obs["observation.environment_state"] + 5.0})
    assert torch.equal(reference, fdp.predict_action_chunk(shifted, noise=noise))
    without = {key: value for key, value in obs.items() if key != "observation.environment_state"}
    assert torch.equal(reference, fdp.predict_action_chunk(without, noise=noise))
    recoloured = dict(obs, **{"observation.images.top": torch.rand_like(obs["observation.images.top"])})
    assert not torch.equal(reference, fdp.predict_action_chunk(recoloured, noise=noise))


@pytest.mark.parametrize(
    ("composition", "zero_layer"), [("blockwise", "conv"), ("blockwise", "linear"), ("output", "conv")]
)
def test_untrained_residual_leaves_the_base_prediction_unchanged(tmp_path, composition, zero_layer):
    base, base_dir = save_base(tmp_path)
    fdp = residual_policy(base_dir, composition=composition, zero_layer=zero_layer)
    base.eval(), fdp.eval()
    obs = fdp.prepare_observations(observations(random_batch()))
    x = torch.randn(4, 16, ACTION_DIM)
    t = torch.randint(0, 100, (4,))
    eps_base = base.model.noise(x, t, base.model.encode(obs))
    eps_fdp = fdp.model.noise(x, t, fdp.model.encode(obs))
    assert torch.equal(eps_base, eps_fdp)
    # ...but the residual does see the de-prioritised modalities: its block outputs are live.
    if composition == "blockwise":
        tokens = fdp.model.residual.encode(obs)
        shifted = dict(obs, **{"observation.images.top": torch.rand_like(obs["observation.images.top"])})
        assert not torch.equal(tokens, fdp.model.residual.encode(shifted))


@pytest.mark.parametrize("composition", ["blockwise", "output", "poco"])
def test_residual_trains_while_the_base_stays_bit_identical(tmp_path, composition):
    _, base_dir = save_base(tmp_path)
    fdp = residual_policy(base_dir, composition=composition)
    fdp.train()
    frozen = {name: p.clone() for name, p in fdp.model.base.named_parameters()}
    optimizer = torch.optim.AdamW(fdp.get_optim_params(), lr=1e-3, weight_decay=1e-3)
    optimized = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert optimized.isdisjoint(id(p) for p in fdp.model.base.parameters())
    assert not fdp.model.base.training and not any(p.requires_grad for p in fdp.model.base.parameters())
    for step in range(3):
        loss, _ = fdp.forward(random_batch(seed=step))
        optimizer.zero_grad()
        loss.backward()
        grads = [p.grad for p in fdp.model.residual.parameters() if p.grad is not None]
        assert grads and max(g.abs().max().item() for g in grads) > 0
        assert all(p.grad is None for p in fdp.model.base.parameters())
        optimizer.step()
        fdp.update()
    for name, p in fdp.model.base.named_parameters():
        assert torch.equal(p, frozen[name]), name


def test_residual_loss_is_the_factorised_objective(tmp_path):
    base, base_dir = save_base(tmp_path)
    fdp = residual_policy(base_dir, composition="output")
    with torch.no_grad():  # make the residual non-zero
        for p in fdp.model.residual.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = random_batch()
    torch.manual_seed(3)
    loss, _ = fdp.forward(batch)
    # Recompute ||eps - eps_theta - eps_phi||^2 by hand with the same random draws.
    torch.manual_seed(3)
    noise = torch.randn_like(batch["action"])
    t = torch.randint(0, 100, (4,))
    x_t = fdp.model.noise_scheduler.add_noise(batch["action"], noise, t)
    obs = fdp.prepare_observations(batch)
    eps_theta = base.eval().model.base(x_t, t, base.model.base.encode(obs))
    eps_phi = fdp.model.residual(x_t, t, fdp.model.residual.encode(obs))
    assert torch.allclose(loss, ((noise - eps_theta - eps_phi) ** 2).mean(), atol=1e-6)


def test_sampling_encodes_once_per_chunk_and_denoises_once_per_ddim_step(tmp_path):
    _, base_dir = save_base(tmp_path)
    fdp = residual_policy(base_dir, composition="blockwise", n_action_steps=4).eval()
    calls = {"base_encoder": 0, "base_dit": 0, "residual_tokenizer": 0, "residual": 0}

    def counter(name):
        def hook(*_):
            calls[name] += 1

        return hook

    fdp.model.base.encoder.register_forward_hook(counter("base_encoder"))
    fdp.model.base.dit.register_forward_hook(counter("base_dit"))
    fdp.model.residual.tokenizer.register_forward_hook(counter("residual_tokenizer"))
    fdp.model.residual.register_forward_hook(counter("residual"))
    frame = {key: value[:, -1] for key, value in observations(random_batch(batch_size=1)).items()}
    fdp.reset()
    actions = [fdp.select_action(frame) for _ in range(8)]  # two chunks of 4
    assert all(a.shape == (1, ACTION_DIM) for a in actions)
    steps = fdp.config.num_inference_steps
    assert calls == {"base_encoder": 2, "base_dit": 2 * steps, "residual_tokenizer": 2, "residual": 2 * steps}


def test_select_action_queues_and_reset():
    policy = FDPPolicy(tiny_config(n_action_steps=3)).eval()
    frame = {key: value[:, -1] for key, value in observations(random_batch(batch_size=1)).items()}
    torch.manual_seed(0)
    first = [policy.select_action(frame) for _ in range(3)]
    assert len(policy._queues["action"]) == 0
    assert len(policy._queues["observation.state"]) == policy.config.n_obs_steps
    policy.reset()
    assert all(len(queue) == 0 for queue in policy._queues.values())
    torch.manual_seed(0)
    again = [policy.select_action(frame) for _ in range(3)]
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))


def test_cfg_drops_the_weaker_modality_at_the_configured_rate():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>env-state", phase="cfg", cfg_drop_prob=0.2))
    dropped = []

    def spy(module, args, kwargs, output):
        drop = args[1] if len(args) > 1 else kwargs.get("drop")
        assert set(drop) == {"observation.environment_state"}  # the de-prioritised group only
        dropped.append(drop["observation.environment_state"].float().mean().item())

    policy.model.base.encoder.register_forward_hook(spy, with_kwargs=True)
    for _ in range(50):
        policy.forward(random_batch(batch_size=64))
    assert abs(sum(dropped) / len(dropped) - 0.2) < 0.03


def test_cfg_drops_the_whole_deprioritised_group_at_once():
    """`prop>vision` with two cameras: in training, a sample keeps both cameras or drops both (never
    one of them), and the prioritised-only condition comes at cfg_drop_prob: over 10,240 samples
    (standard error 0.004) within 0.02. Only the drop mask matters, so a spy stands in for the
    encoder and no ResNet runs."""
    torch.manual_seed(0)
    wrist = "observation.images.wrist"
    config = tiny_config(priority="prop>vision", phase="cfg", cfg_drop_prob=0.2)
    config.input_features[wrist] = PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE)
    policy = FDPPolicy(config)
    cameras = ("observation.images.top", wrist)
    assert policy.deprioritized_keys == cameras
    masks = []

    def encode(observations, drop=None):
        masks.append(drop)
        batch = observations["observation.state"].shape[0]
        return policy.model.base.dit.embed_condition(torch.zeros(batch, policy.model.base.encoder.out_dim))  # (B, D)

    policy.model.base.encode = encode
    batch = random_batch(batch_size=512)
    batch[wrist] = torch.rand(512, 2, *IMAGE_SHAPE, generator=torch.Generator().manual_seed(1))
    for _ in range(20):
        policy.forward(batch)
    assert len(masks) == 20 and all(set(drop) == set(cameras) for drop in masks)
    top, wrist_dropped = (torch.cat([drop[key] for drop in masks]) for key in cameras)
    assert torch.equal(top, wrist_dropped)  # no partial drop: one draw for the whole group
    assert top.numel() == 10240 and abs(top.float().mean().item() - 0.2) < 0.02


def test_cfg_with_zero_weight_equals_the_conditional_model():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state", phase="cfg", cfg_weight=0.0)).eval()
    obs = policy.prepare_observations(observations(random_batch()))
    x, t = torch.randn(4, 16, ACTION_DIM), torch.randint(0, 100, (4,))
    conditional = policy.model.base(x, t, policy.model.base.encode(obs))
    assert torch.allclose(policy.model.noise(x, t, policy.model.encode(obs)), conditional, atol=1e-6)
    policy.config.cfg_weight = 0.1
    guided = policy.model.noise(x, t, policy.model.encode(obs))
    assert not torch.allclose(guided, conditional, atol=1e-6)


def test_poco_with_zero_weight_equals_the_base(tmp_path):
    base, base_dir = save_base(tmp_path)
    poco = residual_policy(base_dir, composition="poco", poco_weight=0.0).eval()
    base.eval()
    obs = poco.prepare_observations(observations(random_batch()))
    x, t = torch.randn(4, 16, ACTION_DIM), torch.randint(0, 100, (4,))
    assert torch.equal(poco.model.noise(x, t, poco.model.encode(obs)), base.model.noise(x, t, base.model.encode(obs)))


def test_ema_weights_are_used_in_eval_and_restored_for_training():
    policy = FDPPolicy(tiny_config(ema_decay=0.5))
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=0.5)
    for step in range(3):
        loss, _ = policy.forward(random_batch(seed=step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    trained = [p.clone() for p in policy.get_optim_params()]
    policy.eval()
    shadow = [p.clone() for p in policy.get_optim_params()]
    assert any(not torch.equal(a, b) for a, b in zip(trained, shadow, strict=True))
    assert all(torch.equal(s, e) for s, e in zip(shadow, policy.lifecycle.ema.shadow_params, strict=True))
    policy.train()
    assert all(torch.equal(a, b) for a, b in zip(trained, policy.get_optim_params(), strict=True))


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (lambda b: b.update({"observation.images.top": torch.rand(4, 2, 3, 16, 16)}), "'observation.images.top' has shape"),
        (lambda b: b["observation.state"].__setitem__((0, 0, 0), float("nan")), "'observation.state' contains NaN"),
        (lambda b: b.pop("observation.environment_state"), "'observation.environment_state' is missing"),
        (lambda b: b.update({"observation.state": torch.randn(4, 3, 5)}), "holds 3 steps"),
    ],
)
def test_bad_observations_fail_naming_the_key(change, fragment):
    policy = FDPPolicy(tiny_config(priority="prop,vision,env-state"))
    batch = random_batch()
    change(batch)
    with pytest.raises((ValueError, KeyError)) as error:
        policy.forward(batch)
    assert fragment in str(error.value)


def test_paper_sized_parameter_counts():
    """DiT-S base and the residual's zero-layer variants at the paper's visual setting
    (two 96x96 cameras, 3 observation steps, 15-step chunks)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_fdp.policy.configuration_fdp import FDPConfig
    from lerobot_fdp.nn.blockwise_residual import BlockwiseResidual

    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
    }
    config = FDPConfig(
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (9,))},
        n_obs_steps=3,
        horizon=15,
        n_action_steps=8,
        priority="prop>vision",
        device="cpu",
    )
    with torch.device("meta"):
        base = FDPPolicy(config).model.base
        conv, linear = (
            BlockwiseResidual(features, 3, 15, 9, 384, 12, 6, zero_layer=kind) for kind in ("conv", "linear")
        )
    millions = lambda m: sum(p.numel() for p in m.parameters()) / 1e6  # noqa: E731
    assert 25 < millions(base) < 40  # paper: ~30M prop base
    assert 45 < millions(conv) < 65  # paper: ~55M
    assert 250 < millions(linear) < 330  # paper: ~290M


def test_a_deep_copy_trains_and_averages_its_own_parameters():
    """``copy.deepcopy(policy)`` (a target network, a second run): its optimizer parameters and its EMA
    are its own, never the original's."""
    import copy

    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state"))
    clone = copy.deepcopy(policy)
    own = {id(p) for p in clone.model.parameters() if p.requires_grad}
    assert {id(p) for p in clone.get_optim_params()} == own
    assert own.isdisjoint(id(p) for p in policy.get_optim_params())
    clone.update()
    assert clone.lifecycle.ema is not None and policy.lifecycle.ema is None
