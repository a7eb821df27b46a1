"""Chained priorities (``prop>env-state>vision``): each level a residual over the frozen levels below.

A base on ``prop``; level 1 on ``prop`` and ``env-state`` over the frozen base; level 2 on all three
over the frozen base and level 1. Each level is its own residual-phase policy built over the previous
level's checkpoint (``base_path``), as each is its own ``lerobot-train`` run.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import ACTION_DIM, FEATURES, TINY_FLAGS, random_batch, tiny_config
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors.torch import load_file

from lerobot_fdp.policy.model_card import build_model_card
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

STATE, ENV, IMAGE = "observation.state", "observation.environment_state", "observation.images.top"
TACTILE = "observation.tactile"
CHAIN = ("prop", "env-state", "vision")
BIN = Path(sys.executable).parent
CLI_ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
# A fourth modality for a four-group chain.
WITH_TACTILE = {**FEATURES, TACTILE: PolicyFeature(FeatureType.STATE, (6,))}


def perturbed(policy: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Non-zero weights everywhere (zero layers included), so that equalities mean something."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=generator))
    return policy


def chain(tmp_path, groups=CHAIN, features=None, **config) -> list[FDPPolicy]:
    """The base and every level of ``groups``, each saved and the next built over it; every level but
    the last has perturbed weights. Returns the policies, base first, in eval mode."""
    extra = {"input_features": dict(features)} if features else {}
    torch.manual_seed(0)
    base = perturbed(FDPPolicy(tiny_config(priority=">".join(groups), **extra, **config)), seed=0)
    base.save_pretrained(tmp_path / "level0")
    policies = [base]
    for level in range(1, len(groups)):
        policy = FDPPolicy(tiny_config(priority=">".join(groups[: level + 1]), phase="residual",
                                       base_path=str(tmp_path / f"level{level - 1}"), **extra, **config))
        if level < len(groups) - 1:
            perturbed(policy.model.residual, seed=level)  # as training would: the levels below stay as loaded
        policy.save_pretrained(tmp_path / f"level{level}")
        policies.append(policy)
    return [policy.eval() for policy in policies]


def window(batch):
    return {key: value for key, value in batch.items() if key != "action"}


@pytest.mark.parametrize(("composition", "zero_layer"), [("blockwise", "conv"), ("blockwise", "linear"), ("output", "conv")])
def test_a_new_level_predicts_exactly_what_the_level_below_does(tmp_path, composition, zero_layer):
    base, level1, level2 = chain(tmp_path, composition=composition, zero_layer=zero_layer)
    assert len(level2.model.frozen_residuals) == 1 and len(level1.model.frozen_residuals) == 0
    for a, b, c in zip(base.model.base.state_dict().values(), level1.model.base.state_dict().values(),
                       level2.model.base.state_dict().values(), strict=True):
        assert torch.equal(a, b) and torch.equal(b, c)
    for frozen, trained in zip(level2.model.frozen_residuals[0].state_dict().values(), level1.model.residual.state_dict().values(),
                               strict=True):
        assert torch.equal(frozen, trained)
    observations = window(random_batch())
    noise = torch.randn(4, 16, ACTION_DIM)
    chunks = [policy.predict_action_chunk(observations, noise=noise.clone()) for policy in (base, level1, level2)]
    assert torch.equal(chunks[2], chunks[1])  # bit for bit, before any update
    assert not torch.allclose(chunks[1], chunks[0])  # level 1 does move the base's actions
    # Level 2 reads the camera (its encodings are live); levels 0 and 1 never do.
    obs = level2.prepare_observations(observations)
    recoloured = dict(obs, **{IMAGE: torch.rand_like(obs[IMAGE])})
    assert not torch.equal(level2.model.residual.encode(obs), level2.model.residual.encode(recoloured))
    assert torch.equal(level1.model.encode(obs)[1][0], level1.model.encode(recoloured)[1][0])


def test_any_number_of_groups_chains_level_by_level(tmp_path):
    policies = chain(tmp_path, groups=("prop", "env-state", TACTILE, "vision"), features=WITH_TACTILE)
    top = policies[-1]
    assert [len(p.model.frozen_residuals) for p in policies[1:]] == [0, 1, 2]
    observations = window(random_batch())
    observations[TACTILE] = torch.randn(4, 2, 6)
    noise = torch.randn(4, 16, ACTION_DIM)
    chunks = [p.predict_action_chunk(observations, noise=noise.clone()) for p in policies]
    assert torch.equal(chunks[3], chunks[2]) and not torch.allclose(chunks[2], chunks[1])
    assert [list(level.tokenizer.keys) for level in top.model.residual_levels] == [
        [STATE, ENV], [STATE, ENV, TACTILE], [STATE, ENV, TACTILE, IMAGE]]


@pytest.mark.parametrize("composition", ["blockwise", "output"])
def test_training_a_level_keeps_every_lower_level_bit_identical(tmp_path, composition):
    *_, level2 = chain(tmp_path, composition=composition)
    level2.train()
    frozen = {name: p.clone() for name, p in level2.model.named_parameters() if not name.startswith("residual.")}
    assert frozen and not level2.model.base.training and not level2.model.frozen_residuals.training
    optimizer = torch.optim.AdamW(level2.get_optim_params(), lr=1e-3, weight_decay=1e-3)
    optimized = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert optimized == {id(p) for p in level2.model.residual.parameters()}
    before = {name: p.clone() for name, p in level2.model.residual.named_parameters()}
    for step in range(3):
        loss, _ = level2.forward(random_batch(seed=step))
        optimizer.zero_grad()
        loss.backward()
        assert all(p.grad is None for name, p in level2.model.named_parameters() if name in frozen)
        optimizer.step()
        level2.update()
    for name, p in level2.model.named_parameters():
        if name in frozen:
            assert torch.equal(p, frozen[name]), name
    assert any(not torch.equal(p, before[name]) for name, p in level2.model.residual.named_parameters())


def test_the_loss_of_a_level_is_the_chained_objective(tmp_path):
    """``||eps - eps_theta - eps_1 - eps_2||^2`` (output composition, by hand)."""
    base, level1, level2 = chain(tmp_path, composition="output")
    perturbed(level2.model.residual, seed=7)
    batch = random_batch()
    level2.train()
    torch.manual_seed(3)
    loss, _ = level2.forward(batch)
    torch.manual_seed(3)
    noise = torch.randn_like(batch["action"])
    t = torch.randint(0, 100, (4,))
    x_t = level2.model.noise_scheduler.add_noise(batch["action"], noise, t)
    obs = level2.prepare_observations(batch)
    eps_theta = base.model.base(x_t, t, base.model.base.encode(obs))
    eps_1 = level1.model.residual(x_t, t, level1.model.residual.encode(obs))
    eps_2 = level2.model.residual(x_t, t, level2.model.residual.encode(obs))
    assert torch.allclose(loss, ((noise - eps_theta - eps_1 - eps_2) ** 2).mean(), atol=1e-6)


@pytest.mark.parametrize("composition", ["blockwise", "output"])
def test_a_saved_level_is_self_contained(tmp_path, composition):
    *_, level2 = chain(tmp_path, composition=composition)
    perturbed(level2.model.residual, seed=5)
    level2.save_pretrained(tmp_path / "top")
    loaded = FDPPolicy.from_pretrained(tmp_path / "top").eval()
    assert loaded.config.base_source == str(tmp_path / "level1") and loaded.config.base_path is None
    observations = window(random_batch())
    noise = torch.randn(4, 16, ACTION_DIM)
    assert torch.equal(loaded.predict_action_chunk(observations, noise=noise.clone()),
                       level2.predict_action_chunk(observations, noise=noise.clone()))


def test_a_level_can_be_adapted_with_its_groups(tmp_path):
    """The same three groups over a level-2 checkpoint fine-tune its top residual, all else frozen."""
    *_, level2 = chain(tmp_path)
    level2.save_pretrained(tmp_path / "top")
    adapted = FDPPolicy(tiny_config(priority="prop>env-state>vision", phase="residual", base_path=str(tmp_path / "top")))
    assert len(adapted.model.frozen_residuals) == 1
    assert {name for name, p in adapted.model.named_parameters() if p.requires_grad} == {
        f"residual.{name}" for name, _ in adapted.model.residual.named_parameters()}


@pytest.mark.parametrize(
    ("level0_groups", "priority", "fragment"),
    [
        (CHAIN, "prop>env-state>vision",
         "has 3 groups: each residual level trains over the level below it, so --policy.base_path must be a "
         "residual checkpoint of priority 'prop>env-state'"),
        (("prop", "env-state"), "prop>vision>env-state", "must start with the groups of the checkpoint it adds a level to"),
    ],
)
def test_a_level_over_the_wrong_checkpoint_fails_naming_it(tmp_path, level0_groups, priority, fragment):
    base = FDPPolicy(tiny_config(priority=">".join(level0_groups)))
    base.save_pretrained(tmp_path / "level0")
    below = tmp_path / "level0"
    if len(level0_groups) == 2 and priority.count(">") == 2:  # a level-1 checkpoint to build the bad level 2 on
        FDPPolicy(tiny_config(priority="prop>env-state", phase="residual", base_path=str(below))).save_pretrained(
            tmp_path / "level1")
        below = tmp_path / "level1"
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        FDPPolicy(tiny_config(priority=priority, phase="residual", base_path=str(below)))


def test_levels_must_share_the_composition_and_two_group_methods_refuse_chains(tmp_path):
    chain(tmp_path, groups=("prop", "env-state"))
    with pytest.raises(ValueError, match="Adding a residual level to .* needs --policy.composition=blockwise"):
        FDPPolicy(tiny_config(priority="prop>env-state>vision", phase="residual", composition="output",
                              base_path=str(tmp_path / "level1")))
    with pytest.raises(ValueError, match="cannot train over .* give the same groups"):
        FDPPolicy(tiny_config(priority="prop>env-state>vision>observation.tactile", phase="residual",
                              input_features=dict(WITH_TACTILE), base_path=str(tmp_path / "level1")))
    for method in ({"phase": "cfg"}, {"phase": "residual", "composition": "poco", "base_path": str(tmp_path / "level1")}):
        with pytest.raises(ValueError, match="has 3 groups, but .* composes two"):
            FDPPolicy(tiny_config(priority="prop>env-state>vision", **method))


def test_a_failed_input_drops_only_the_levels_that_read_it(tmp_path, caplog):
    """A failed camera (group 2) leaves the base and level 1 acting; a missing env-state (group 1)
    leaves the base alone."""
    base, level1, level2 = chain(tmp_path)
    perturbed(level2.model.residual, seed=9)
    observations = window(random_batch())
    noise = torch.randn(4, 16, ACTION_DIM)

    def chunk(policy, obs):
        return policy.predict_action_chunk(obs, noise=noise.clone())

    black = dict(observations, **{IMAGE: torch.zeros_like(observations[IMAGE])})
    with caplog.at_level(logging.WARNING):
        assert torch.equal(chunk(level2, black), chunk(level1, black))
    assert "acting on the levels below the failed input's group" in caplog.text
    no_env = {key: value for key, value in observations.items() if key != ENV}
    assert torch.equal(chunk(level2, no_env), chunk(base, no_env))
    assert not torch.allclose(chunk(level2, observations), chunk(level1, observations))


def test_the_model_card_names_every_level(tmp_path):
    *_, level2 = chain(tmp_path)
    card = build_model_card(level2.config, "local/tiny").content
    assert "0. level 0, base (frozen): `observation.state`" in card
    assert "1. level 1, residual (frozen): `observation.state`, `observation.environment_state`" in card
    assert ("2. level 2, residual (trained last, the level this checkpoint adds): `observation.state`, "
            "`observation.environment_state`, `observation.images.top`") in card
    assert f"**Trained over:** `{tmp_path / 'level1'}`" in card


# --- through LeRobot's CLIs -------------------------------------------------------------------


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    """Two Metaworld reach-v3 demonstrations with state, object state and one 32x32 camera."""
    data = tmp_path_factory.mktemp("chain") / "reach"
    record = subprocess.run(
        [str(BIN / "lerobot-fdp-record"), "--env", "metaworld", "--task", "reach-v3", "--episodes", "2",
         "--cameras", "corner2", "--image-size", "32", "--output", str(data)],
        capture_output=True, text=True, env=CLI_ENV, timeout=300,
    )
    assert record.returncode == 0, record.stderr[-3000:]
    return data


@pytest.fixture(scope="module")
def reach_base(reach_demos, tmp_path_factory):
    """A base on ``prop``, level 0 of the chain."""
    return lerobot_train(reach_demos, tmp_path_factory.mktemp("chain") / "level0", "--policy.priority=prop>env-state>vision")


def lerobot_train(data, out, *flags):
    command = [str(BIN / "lerobot-train"), "--dataset.repo_id=local/reach", f"--dataset.root={data}",
               "--policy.type=fdp", "--policy.push_to_hub=false", *TINY_FLAGS, "--steps=10", "--batch_size=8",
               "--save_freq=10", "--log_freq=5", "--num_workers=0", "--wandb.enable=false", f"--output_dir={out}",
               *flags]
    result = subprocess.run(command, capture_output=True, text=True, env=CLI_ENV, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow
def test_each_level_is_one_lerobot_train_run_and_the_top_one_runs_in_lerobot_eval(reach_demos, reach_base, tmp_path):
    """base (prop) -> level 1 (prop>env-state) -> level 2 (prop>env-state>vision), each a lerobot-train
    run over the previous checkpoint; the frozen levels leave training bit-identical; lerobot-eval
    rolls the top level out in MuJoCo; its hub card names every level. Block-wise here; the output
    composition's chain is the same code path through the CLIs, its levels checked in-process above
    (bit-identical training, the saved level self-contained)."""
    composition = "blockwise"
    levels = [reach_base]
    for priority in ("prop>env-state", "prop>env-state>vision"):
        levels.append(lerobot_train(reach_demos, tmp_path / f"level{len(levels)}", f"--policy.priority={priority}",
                                    "--policy.phase=residual", f"--policy.base_path={levels[-1]}",
                                    f"--policy.composition={composition}"))
    weights = [load_file(level / "model.safetensors") for level in levels]
    # Level 1 froze the base; level 2 froze the base and level 1 (whose residual it holds as frozen level 0).
    below = {**{k: v for k, v in weights[1].items() if k.startswith("base.")},
             **{"frozen_residuals.0." + k.removeprefix("residual."): v for k, v in weights[1].items()
                if k.startswith("residual.")}}
    assert all(torch.equal(weights[1][k], v) for k, v in weights[0].items() if k.startswith("base."))
    assert below and all(torch.equal(weights[2][k], v) for k, v in below.items())
    trained = [k for k in weights[2] if k.startswith("residual.")]
    assert any(not torch.equal(weights[2][k], torch.zeros_like(weights[2][k])) for k in trained)
    config = json.loads((levels[2] / "config.json").read_text())
    assert config["base_path"] is None and config["base_source"] == str(levels[1])
    evaluation = subprocess.run(
        [str(BIN / "lerobot-eval"), f"--policy.path={levels[2]}", "--policy.device=cpu", "--env.type=fdp_metaworld",
         "--env.task=reach-v3", "--env.cameras=corner2", "--env.image_size=32", "--env.episode_length=24",
         "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}"],
        capture_output=True, text=True, env=CLI_ENV, timeout=300,
    )
    assert evaluation.returncode == 0, evaluation.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    card = build_model_card(FDPPolicy.from_pretrained(levels[2]).config, "local/reach").content
    assert "level 1, residual (frozen): `observation.state`, `observation.environment_state`" in card
