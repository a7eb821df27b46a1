"""The networks' initialisation: one ``initialize_weights`` per network sets every parameter."""

from __future__ import annotations

import pytest
import torch
from conftest import ACTION_DIM, FEATURES, tiny_config

from lerobot_fdp.nn.blockwise_residual import BlockwiseResidual
from lerobot_fdp.nn.conditional_dit import ConditionalDiT


def poisoned(network: torch.nn.Module) -> torch.nn.Module:
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.fill_(float("nan"))
    return network


def test_the_conditioned_dit_initialises_every_parameter_in_its_initialize_weights():
    network = poisoned(ConditionalDiT(dict(FEATURES), ACTION_DIM, tiny_config()))
    network.encoder.initialize_weights()
    network.dit.initialize_weights("gaussian")
    unset = [name for name, p in network.named_parameters() if torch.isnan(p).any()]
    assert not unset, unset
    dit = network.dit
    assert all(not block.modulation[-1].weight.any() for block in dit.blocks)  # AdaLN-Zero
    bound = (6 / sum(dit.cond_embed.weight.shape)) ** 0.5  # Xavier-uniform, DiT's recipe
    assert dit.cond_embed.weight.abs().max() <= bound and not dit.cond_embed.bias.any()
    assert 0.01 < dit.final.linear.weight.std() < 0.03  # the paper's gaussian final layer


@pytest.mark.parametrize("zero_layer", ["conv", "linear"])
def test_the_blockwise_residual_initialises_every_parameter_and_starts_at_zero(zero_layer):
    config = tiny_config()
    residual = BlockwiseResidual(
        dict(FEATURES), n_obs_steps=2, horizon=16, action_dim=ACTION_DIM, dim=config.dim_model,
        n_layers=config.n_layers, n_heads=config.n_heads, zero_layer=zero_layer,
    )
    poisoned(residual).initialize_weights()
    unset = [name for name, p in residual.named_parameters() if torch.isnan(p).any()]
    assert not unset, unset
    assert all(not p.any() for p in residual.zero_layers.parameters())
    image_embed = residual.tokenizer.embed["observation_images_top"]
    bound = (6 / (image_embed.weight.shape[0] + image_embed.weight[0].numel())) ** 0.5  # patch embed as a linear map
    assert image_embed.weight.abs().max() <= bound and image_embed.weight.std() > bound / 4
