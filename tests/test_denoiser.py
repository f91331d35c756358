"""Tests for cadiff_torchrl.modules.denoiser.AsyncDiffusionDenoiser."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from test_samplers import StepRecorder
from torch import nn

from cadiff_torchrl import keys
from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.objectives.adm import ADMLoss

X_DIM, S_DIM, A_DIM = 12, 2, 1


def _denoiser(net: nn.Module | None = None, **kwargs) -> AsyncDiffusionDenoiser:
    net = net or ResidualMLPScoreNet(x_dim=4, guidance_dim=6, hidden_dim=16)
    kwargs.setdefault("delta", 10)
    return AsyncDiffusionDenoiser(network=net, schedule=NoiseSchedule(), **kwargs)


def _td(*batch: int, x_dim: int = 4) -> TensorDict:
    return TensorDict(
        {
            keys.LATENT: torch.randn(*batch, x_dim),
            keys.PREV_STATE_DENOISED: torch.randn(*batch, 4),
            keys.PREV_ACTION: torch.randn(*batch, 2),
        },
        list(batch),
    )


# ---------------------------------------------------------------- contract
def test_keys_follow_contract_defaults():
    den = _denoiser()
    assert den.in_keys == [keys.LATENT, keys.PREV_STATE_DENOISED, keys.PREV_ACTION]
    assert den.out_keys == [keys.STATE_DENOISED]
    assert isinstance(den.network, nn.Module)


@pytest.mark.parametrize("batch", [(5,), (3, 4)])
def test_forward_writes_out_key_with_input_shape(batch):
    out = _denoiser()(_td(*batch))
    assert out[keys.STATE_DENOISED].shape == (*batch, 4)


def test_delta_zero_is_identity():
    td = _td(6)
    out = _denoiser(delta=0)(td.clone())
    torch.testing.assert_close(out[keys.STATE_DENOISED], td[keys.LATENT], rtol=0, atol=0)


def test_scalar_reward_denoising_with_unet():
    net = UNet1DScoreNet(x_dim=1, guidance_dim=6)
    den = _denoiser(net, in_key=("next", keys.REWARD), out_key=keys.REWARD_DENOISED)
    td = _td(7).set(("next", keys.REWARD), torch.randn(7, 1))
    assert den(td)[keys.REWARD_DENOISED].shape == (7, 1)


def test_auto_delta_uses_schedule_rule():
    den = _denoiser(delta="auto", noise_std=0.5, data_std=2.0)
    assert den.delta == NoiseSchedule().delta_for_std(0.25)
    assert den.start_step == den.delta


def test_no_grad_by_default_and_differentiable_when_inputs_require_grad():
    den = _denoiser()
    with torch.no_grad():
        den.network.out.weight.normal_()
    td = _td(5)
    assert not den(td.clone())[keys.STATE_DENOISED].requires_grad
    guidance = td[keys.PREV_STATE_DENOISED].clone().requires_grad_(True)
    td.set(keys.PREV_STATE_DENOISED, guidance)
    out = den(td)[keys.STATE_DENOISED]
    (g,) = torch.autograd.grad(out.sum(), guidance)
    assert g.abs().max().item() > 0.0


def test_ddpm_and_sdedit_same_seed_identical_different_seed_different():
    td = _td(8)
    den = _denoiser(sampler="ddpm", start_step=30, num_sampling_steps=4)
    with torch.no_grad():
        den.network.out.weight.normal_()
    x, g = den.read_inputs(td)
    run = lambda s: den.denoise(x, g, generator=torch.Generator().manual_seed(s))  # noqa: E731
    torch.testing.assert_close(run(0), run(0), rtol=0, atol=0)
    assert (run(0) - run(1)).abs().max().item() > 1e-4


# -------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delta": -1}, "delta"),
        ({"delta": 501}, "delta"),
        ({"delta": "auto"}, "noise_std"),
        ({"delta": 1.5}, "delta"),
        ({"delta": 20, "start_step": 10}, "start_step"),
        ({"sampler": "euler"}, "sampler"),
        ({"score_offset": -1}, "score_offset"),
        ({"score_offset": 1.5}, "score_offset"),
        ({"num_sampling_steps": 0}, "num_sampling_steps"),
        ({"data_std": 0.0}, "data_std"),
        ({"in_key": keys.OBSERVATION_CLEAN}, "clean"),
        ({"guidance_keys": ()}, "guidance_keys"),
    ],
)
def test_bad_constructor_arguments_raise_naming_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _denoiser(**kwargs)


def test_guidance_dimension_mismatch_raises():
    td = _td(5).set(keys.PREV_ACTION, torch.randn(5, 3))
    with pytest.raises(ValueError, match="last dim 6"):
        _denoiser()(td)


def test_input_dimension_mismatch_raises():
    with pytest.raises(ValueError, match="last dim 4"):
        _denoiser()(_td(5, x_dim=3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize("key", [keys.LATENT, keys.PREV_ACTION])
def test_non_finite_inputs_raise(bad, key):
    td = _td(5)
    td[key][2, 0] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        _denoiser()(td)


# ------------------------------------------------------ denoising capability
@pytest.fixture
def one_thread():
    # Small nets: intra-op threads only add contention on a shared 2-core runner.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _manifold_batch(n: int, gen: torch.Generator, std: float) -> tuple[TensorDict, torch.Tensor]:
    """Points on a closed curve embedded in 12 dims (unit per-dim scale), guided by the past.

    Clean ``x0 = [cos t, sin t, cos 2t, sin 2t] W``; guidance: the previous point's
    ``(cos, sin)`` (noisy, std 0.1) and the "action" ``a = t - t_prev``.
    """
    basis = torch.linalg.qr(torch.randn(X_DIM, 4, generator=torch.Generator().manual_seed(0)))[0]
    w = basis.T * math.sqrt(X_DIM / 2)
    a = (torch.rand(n, generator=gen) - 0.5) * 0.6
    t = torch.rand(n, generator=gen) * 2 * math.pi
    x0 = torch.stack([t.cos(), t.sin(), (2 * t).cos(), (2 * t).sin()], -1) @ w
    prev = torch.stack([(t - a).cos(), (t - a).sin()], -1)
    prev = prev + 0.1 * torch.randn(n, S_DIM, generator=gen)
    x = x0 + std * torch.randn(x0.shape, generator=gen)
    td = TensorDict(
        {keys.LATENT: x, keys.PREV_STATE_DENOISED: prev, keys.PREV_ACTION: a[:, None]}, [n]
    )
    return td, x0


def _train_and_score(
    net: nn.Module, *, delta: int | str, std: float, steps: int, batch: int
) -> tuple[float, int]:
    """Train ADM on perturbed samples only; return (MSE ratio denoised/perturbed, delta)."""
    gen = torch.Generator().manual_seed(1)
    den = AsyncDiffusionDenoiser(
        network=net, schedule=NoiseSchedule(), delta=delta, noise_std=std, num_sampling_steps=2
    )
    loss_fn = ADMLoss(den, generator=gen)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        td, _ = _manifold_batch(batch, gen, std)  # clean x0 is never shown to the loss
        loss = loss_fn(td)["loss_adm"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    td, x0 = _manifold_batch(2000, torch.Generator().manual_seed(99), std)
    with torch.no_grad():
        out = den(td.clone())[keys.STATE_DENOISED]
    perturbed = (td[keys.LATENT] - x0).pow(2).mean().item()
    return (out - x0).pow(2).mean().item() / perturbed, den.delta


def test_mlp_adm_halves_the_perturbation_mse_at_std_half(one_thread):
    torch.manual_seed(0)
    net = ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=S_DIM + A_DIM, hidden_dim=64)
    ratio, _ = _train_and_score(net, delta="auto", std=0.5, steps=300, batch=256)
    assert ratio <= 0.5  # measured about 0.19


@pytest.mark.slow  # learning
def test_unet_adm_halves_the_perturbation_mse_at_std_half(one_thread):
    torch.manual_seed(0)
    net = UNet1DScoreNet(x_dim=X_DIM, guidance_dim=S_DIM + A_DIM, channels=(8, 16))
    ratio, _ = _train_and_score(net, delta="auto", std=0.5, steps=200, batch=128)
    assert ratio <= 0.5


@pytest.mark.slow  # learning
def test_auto_delta_lies_in_best_range_of_a_sweep(one_thread):
    # measured (300 steps): 15: 0.90, 35: 0.62, 55: 0.24, auto=73: 0.19, 95: 0.39, 120: 0.83
    ratios = {}
    auto = NoiseSchedule().delta_for_std(0.5)
    for delta in (15, 35, 55, auto, 95, 120):
        torch.manual_seed(0)
        net = ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=S_DIM + A_DIM, hidden_dim=64)
        ratios[delta], _ = _train_and_score(net, delta=delta, std=0.5, steps=300, batch=256)
    best = min(ratios.values())
    # "best range": sweep values within 25 % of the best ratio
    assert ratios[auto] <= 1.25 * best, ratios


# ------------------------------------------------------------ tweedie sampler
def test_tweedie_sampler_reads_the_score_once_at_delta_plus_offset():
    net = StepRecorder(ResidualMLPScoreNet(x_dim=4, guidance_dim=6, hidden_dim=16))
    den = _denoiser(net, delta=10, sampler="tweedie", score_offset=3)
    td = _td(5)
    x, g = td[keys.LATENT], torch.cat([td[keys.PREV_STATE_DENOISED], td[keys.PREV_ACTION]], -1)
    out = den.denoise(x, g)
    assert net.steps == [13]  # one call, at delta + score_offset
    sched = den.schedule
    eps = net.net(den.to_diffusion(x), torch.full((), 13), g)
    scale = (1 - sched.abar64[10]) / math.sqrt(1 - sched.abar64[13])
    expected = (den.to_diffusion(x) - scale * eps) / math.sqrt(sched.abar64[10])
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-5)
    den.set_delta(499)
    assert den.score_step == 500  # capped at K


def test_generate_with_an_end_step_never_evaluates_at_or_below_it():
    net = StepRecorder(ResidualMLPScoreNet(x_dim=4, guidance_dim=6, hidden_dim=16))
    g, den = torch.randn(3, 6), _denoiser(net, delta=60)
    den.generate(g, torch.randn(3, 4), num_steps=3, end_step=60)
    assert net.steps == [500, 353, 207]
    net.steps.clear()
    den.generate(g, torch.randn(3, 4), num_steps=3)  # the full chain, down to 0
    assert net.steps == [500, 333, 167]
    with pytest.raises(ValueError, match="end_step"):
        den.generate(g, torch.randn(3, 4), num_steps=3, end_step=501)


def test_an_unknown_sampler_is_refused_by_name_at_build_and_per_call():
    from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet

    net = ResidualMLPScoreNet(x_dim=2, guidance_dim=0)
    with pytest.raises(ValueError, match=r"sampler must be .* got 'euler'"):
        AsyncDiffusionDenoiser(
            network=net, schedule=NoiseSchedule(), guidance_keys=(), sampler="euler"
        )
    den = AsyncDiffusionDenoiser(network=net, schedule=NoiseSchedule(), guidance_keys=())
    with pytest.raises(ValueError, match=r"sampler must be .* got 'euler'"):
        den.denoise(torch.zeros(3, 2), None, sampler="euler")
