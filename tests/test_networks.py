"""Tests for cadiff_torchrl.modules.score_networks (residual MLP and 1-D U-Net)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cadiff_torchrl.modules.score_networks import (
    ResidualMLPScoreNet,
    UNet1DScoreNet,
    sinusoidal_embedding,
)

NETS = [ResidualMLPScoreNet, UNet1DScoreNet]


def _randomise_output(net: nn.Module) -> nn.Module:
    # The output layer is zero-initialised; randomise it so outputs depend on inputs.
    gen = torch.Generator().manual_seed(0)
    for name, p in net.named_parameters():
        if name.startswith(("out.", "conv_out.", "pos", "cond.null_token")):
            with torch.no_grad():
                p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    return net


@pytest.mark.parametrize("net_cls", NETS)
@pytest.mark.parametrize("x_dim", [1, 12, 13])
@pytest.mark.parametrize("batch", [(5,), (3, 4)])
def test_output_shape_matches_input_for_any_batch_and_scalar_x(net_cls, x_dim, batch):
    net = net_cls(x_dim=x_dim, guidance_dim=3)
    out = net(torch.randn(*batch, x_dim), torch.randint(0, 500, batch), torch.randn(*batch, 3))
    assert out.shape == (*batch, x_dim)
    assert bool(torch.isfinite(out).all())


@pytest.mark.parametrize("net_cls", NETS)
def test_zero_initialised_output_predicts_zero_noise(net_cls):
    net = net_cls(x_dim=4, guidance_dim=2)
    out = net(torch.randn(6, 4), torch.randint(0, 500, (6,)), torch.randn(6, 2))
    assert out.abs().max().item() == 0.0


@pytest.mark.parametrize("net_cls", NETS)
def test_dropped_guidance_equals_null_token_and_kept_guidance_matters(net_cls):
    net = _randomise_output(net_cls(x_dim=4, guidance_dim=2))
    x, k, g = torch.randn(6, 4), torch.randint(0, 500, (6,)), torch.randn(6, 2)
    drop = torch.tensor([True, False, True, False, True, False])
    mixed = net(x, k, g, drop)
    uncond = net(x, k, None)
    cond = net(x, k, g)
    torch.testing.assert_close(mixed[drop], uncond[drop])
    torch.testing.assert_close(mixed[~drop], cond[~drop])
    assert (cond - uncond).abs().max().item() > 1e-3  # guidance changes the prediction
    g_null = net.cond.null_token.expand(6, 2)
    torch.testing.assert_close(net(x, k, g_null), uncond)


@pytest.mark.parametrize("net_cls", NETS)
def test_step_changes_prediction(net_cls):
    net = _randomise_output(net_cls(x_dim=3, guidance_dim=0))
    x = torch.randn(4, 3)
    a, b = net(x, torch.full((4,), 5)), net(x, torch.full((4,), 300))
    assert (a - b).abs().max().item() > 1e-3


@pytest.mark.parametrize("net_cls", NETS)
def test_null_token_gets_gradient_only_from_dropped_rows(net_cls):
    net = _randomise_output(net_cls(x_dim=2, guidance_dim=3))
    x, k, g = torch.randn(4, 2), torch.randint(0, 500, (4,)), torch.randn(4, 3)
    net(x, k, g, torch.zeros(4, dtype=torch.bool)).sum().backward()
    null_grad = net.cond.null_token.grad
    assert null_grad is None or null_grad.abs().max().item() == 0.0
    net.zero_grad()
    net(x, k, g, torch.ones(4, dtype=torch.bool)).sum().backward()
    assert net.cond.null_token.grad.abs().max().item() > 0.0


def test_sinusoidal_embedding_golden_values():
    emb = sinusoidal_embedding(torch.tensor([0, 1]), 4)
    torch.testing.assert_close(emb[0], torch.tensor([1.0, 1.0, 0.0, 0.0]))
    # freqs = 10000^(-i/2) for i = 0, 1  ->  (1, 0.01)
    expected = torch.tensor([1.0, 0.01]).cos().tolist() + torch.tensor([1.0, 0.01]).sin().tolist()
    torch.testing.assert_close(emb[1], torch.tensor(expected))


@pytest.mark.parametrize("net_cls", NETS)
def test_bad_dimensions_raise(net_cls):
    with pytest.raises(ValueError, match="x_dim"):
        net_cls(x_dim=0)
    with pytest.raises(ValueError, match="guidance_dim"):
        net_cls(x_dim=2, guidance_dim=-1)


def test_unet_rejects_empty_channels():
    with pytest.raises(ValueError, match="channels"):
        UNet1DScoreNet(x_dim=4, channels=())


def test_network_step_embedding_matches_sinusoidal_embedding():
    net = ResidualMLPScoreNet(x_dim=2, guidance_dim=0, embed_dim=16)
    k = torch.tensor([0, 3, 250, 500])
    args = k.float().unsqueeze(-1) * net.cond.freqs
    torch.testing.assert_close(torch.cat([args.cos(), args.sin()], -1), sinusoidal_embedding(k, 16))


@pytest.mark.parametrize("cls", [ResidualMLPScoreNet, UNet1DScoreNet])
@pytest.mark.parametrize("guidance_dim", [0, 3])
def test_scalar_step_equals_the_step_repeated_per_row(cls, guidance_dim):
    torch.manual_seed(0)
    net = cls(x_dim=4, guidance_dim=guidance_dim)
    for p in net.parameters():  # the zero-initialised output layer would hide differences
        torch.nn.init.normal_(p, std=0.3)
    x = torch.randn(6, 4)
    g = torch.randn(6, 3) if guidance_dim else None
    drop = torch.tensor([True, False] * 3) if guidance_dim else None
    per_row = net(x, torch.full((6,), 7), g, drop)
    shared = net(x, torch.tensor(7), g, drop)
    torch.testing.assert_close(shared, per_row)


def test_guidance_shared_by_the_samples_equals_it_repeated_per_sample():
    """The bisimulation's M samples share one guidance row (ResidualMLPScoreNet computes its
    conditioning once); the result is the network on the repeated guidance, gradients too."""
    torch.manual_seed(0)
    net = ResidualMLPScoreNet(x_dim=4, guidance_dim=3)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.3)
    x = torch.randn(5, 2, 4)
    g = torch.randn(5, 1, 3, requires_grad=True)
    shared = net(x, torch.tensor(9), g)
    repeated = net(x, torch.tensor(9), g.expand(5, 2, 3))
    torch.testing.assert_close(shared, repeated)
    (grad_shared,) = torch.autograd.grad(shared.square().sum(), g)
    (grad_repeated,) = torch.autograd.grad(repeated.square().sum(), g)
    torch.testing.assert_close(grad_shared, grad_repeated)
    with pytest.raises(ValueError, match="shared guidance"):
        net(x, torch.full((5, 2), 9), g)  # one step per row: not a shared conditioning
