"""Tests for cadiff_torchrl.objectives.adm.ADMLoss."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from cadiff_torchrl import keys
from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.objectives.adm import ADMLoss


@pytest.fixture
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _randomised(net: nn.Module) -> nn.Module:
    # Zero-initialised output layers would hide gradients of the inner layers.
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.startswith(("out.", "conv_out.")):
                p.normal_(0.0, 0.3)
    return net


def _denoiser(net_cls=ResidualMLPScoreNet, delta: int = 10) -> AsyncDiffusionDenoiser:
    kwargs = {"hidden_dim": 16} if net_cls is ResidualMLPScoreNet else {"channels": (8,)}
    net = _randomised(net_cls(x_dim=4, guidance_dim=6, **kwargs))
    return AsyncDiffusionDenoiser(network=net, schedule=NoiseSchedule(), delta=delta)


def _td(*batch: int) -> TensorDict:
    return TensorDict(
        {
            keys.LATENT: torch.randn(*batch, 4),
            keys.PREV_STATE_DENOISED: torch.randn(*batch, 4),
            keys.PREV_ACTION: torch.randn(*batch, 2),
            keys.OBSERVATION_CLEAN: torch.randn(*batch, 4),  # present, never read
        },
        list(batch),
    )


@pytest.mark.parametrize("net_cls", [ResidualMLPScoreNet, UNet1DScoreNet])
@pytest.mark.parametrize("batch", [(16,), (4, 5)])
def test_input_unchanged_outputs_finite_and_terms_sum(net_cls, batch):
    loss_fn, td = ADMLoss(_denoiser(net_cls)), _td(*batch)
    before = td.clone()
    out = loss_fn(td)
    assert (td == before).all()
    assert set(td.keys()) == set(before.keys())
    for key in ("loss_adm", "adm_term_a", "adm_term_b"):
        assert out[key].shape == () and math.isfinite(out[key].item())
    assert out["loss_adm"].item() == pytest.approx(
        out["adm_term_a"].item() + out["adm_term_b"].item(), rel=1e-6
    )
    assert not out["adm_term_a"].requires_grad and not out["adm_term_b"].requires_grad


def test_gradients_reach_every_network_parameter_and_nothing_else():
    den = _denoiser()
    encoder = nn.Linear(3, 4)  # an upstream module producing x and the guidance
    td = _td(32)
    obs = torch.randn(32, 3)
    td.set(keys.LATENT, encoder(obs))
    td.set(keys.PREV_STATE_DENOISED, encoder(obs + 1))
    ADMLoss(den)(td)["loss_adm"].backward()
    for name, p in den.network.named_parameters():
        assert p.grad is not None and p.grad.abs().max().item() > 0.0, name
    for name, p in encoder.named_parameters():
        assert p.grad is None, name
    assert [n for n, _ in den.named_parameters() if not n.startswith("network.")] == []


def test_no_guidance_dropout_leaves_null_token_without_gradient():
    den = _denoiser()
    ADMLoss(den, guidance_dropout=0.0)(_td(32))["loss_adm"].backward()
    grad = den.network.cond.null_token.grad
    assert grad is None or grad.abs().max().item() == 0.0


def test_full_guidance_dropout_leaves_guidance_projection_without_gradient():
    den = _denoiser()
    ADMLoss(den, guidance_dropout=1.0)(_td(32))["loss_adm"].backward()
    # eps_hat (no grad) uses the guidance; the regressed predictions all use the null token
    assert den.network.cond.guidance_proj.weight.grad.abs().max().item() < 1e-12
    assert den.network.cond.null_token.grad.abs().max().item() > 0.0


def test_same_generator_seed_gives_identical_loss_and_different_seed_differs():
    den, td = _denoiser(), _td(16)
    run = lambda s: ADMLoss(den, generator=torch.Generator().manual_seed(s))(td)  # noqa: E731
    assert run(3)["loss_adm"].item() == run(3)["loss_adm"].item()
    assert run(3)["loss_adm"].item() != run(4)["loss_adm"].item()


def test_set_keys_reads_renamed_entries():
    den, td = _denoiser(), _td(16)
    expected = ADMLoss(den, generator=torch.Generator().manual_seed(0))(td)["loss_adm"]
    renamed = TensorDict(
        {
            ("next", "x"): td[keys.LATENT],
            "s": td[keys.PREV_STATE_DENOISED],
            "a": td[keys.PREV_ACTION],
        },
        [16],
    )
    loss_fn = ADMLoss(den, generator=torch.Generator().manual_seed(0))
    loss_fn.set_keys(x=("next", "x"), guidance=["s", "a"])
    assert loss_fn.in_keys == [("next", "x"), "s", "a"]
    assert loss_fn(renamed)["loss_adm"].item() == expected.item()
    with pytest.raises(ValueError, match="not an accepted"):
        loss_fn.set_keys(reward="r")


def test_plain_objective_has_no_term_a():
    out = ADMLoss(_denoiser(), asynchronous=False)(_td(16))
    assert out["adm_term_a"].item() == 0.0
    assert out["loss_adm"].item() == out["adm_term_b"].item() > 0.0


def test_delta_at_last_step_has_no_term_b():
    out = ADMLoss(_denoiser(delta=500))(_td(8))
    assert out["adm_term_b"].item() == 0.0 and out["adm_term_a"].item() > 0.0


def test_term_b_prediction_weight_is_in_unit_interval_and_vanishes_near_delta():
    loss_fn = ADMLoss(_denoiser(delta=40), generator=torch.Generator().manual_seed(0))
    _, k, c, _ = loss_fn._term_b_inputs(torch.randn(4096, 4), 40)
    assert bool(((c > 0) & (c <= 1)).all())
    assert int(k.min()) == 41 and int(k.max()) == 500
    ab = NoiseSchedule().abar64
    expected = math.sqrt(1 - ab[41] / ab[40]) / math.sqrt(1 - ab[41])  # sigma_{41|40}/sigma_41
    torch.testing.assert_close(c[k == 41], torch.full_like(c[k == 41], expected))
    assert expected < 0.25  # the unweighted eps-target eps'/c would be > 4x unit noise


def test_term_b_weighs_the_prediction_by_c_k_in_both_branches():
    # a network that predicts a constant 20: term B = E[(20 c_k - eps)^2] = 400 E[c_k^2] + 1,
    # whether term A is computed beside it (one batched call) or not; unweighted, 401
    den = _denoiser(delta=10)
    den.network.register_forward_hook(lambda m, i, o: torch.full_like(o, 20.0))
    gen = torch.Generator().manual_seed(0)
    _, _, c, _ = ADMLoss(den, generator=gen)._term_b_inputs(torch.randn(200_000, 4), 10)
    expected = 400 * float(c.pow(2).mean()) + 1
    assert expected < 401 - 5
    for weight in (1.0, 0.0):
        loss = ADMLoss(den, term_a_weight=weight, generator=torch.Generator().manual_seed(1))
        term_b = float(loss(_td(8192))["adm_term_b"])
        assert abs(term_b - expected) < 1.5, (weight, term_b, expected)


def test_term_a_weight_scales_term_a_and_zero_drops_its_network_calls():
    calls = []
    den = _denoiser()
    den.network.register_forward_hook(lambda m, i, o: calls.append(o.shape[0]))
    full = ADMLoss(den, generator=torch.Generator().manual_seed(0))(_td(8))
    assert calls == [8, 16]  # eps_hat at delta, then terms A and B in one call
    calls.clear()
    half = ADMLoss(den, term_a_weight=0.5, generator=torch.Generator().manual_seed(0))(_td(8))
    torch.testing.assert_close(half["loss_adm"], 0.5 * half["adm_term_a"] + half["adm_term_b"])
    calls.clear()
    only_b = ADMLoss(den, term_a_weight=0.0, generator=torch.Generator().manual_seed(0))(_td(8))
    assert calls == [8]  # term B alone: no stop-gradient estimate, no term A rows
    assert only_b["adm_term_a"] == 0
    torch.testing.assert_close(only_b["loss_adm"], only_b["adm_term_b"])
    assert full["adm_term_a"] > 0


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_inputs_raise(bad):
    td = _td(8)
    td[keys.PREV_STATE_DENOISED][0, 0] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        ADMLoss(_denoiser())(td)


def test_guidance_dimension_mismatch_raises():
    td = _td(8).set(keys.PREV_ACTION, torch.randn(8, 5))
    with pytest.raises(ValueError, match="last dim 6"):
        ADMLoss(_denoiser())(td)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k0": 0}, "k0"),
        ({"k0": 501}, "k0"),
        ({"k0": "auto"}, "k0"),
        ({"guidance_dropout": 1.5}, "guidance_dropout"),
        ({"low_step_fraction": -0.1}, "low_step_fraction"),
        ({"term_a_weight": -1.0}, "term_a_weight"),
        ({"term_a_weight": float("inf")}, "term_a_weight"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ADMLoss(_denoiser(), **kwargs)


def test_non_denoiser_raises_type_error():
    with pytest.raises(TypeError, match="AsyncDiffusionDenoiser"):
        ADMLoss(nn.Linear(2, 2))  # type: ignore[arg-type]


# ------------------------------------------------------------ score matching
MU, S0, DELTA = 0.4, 0.6, 40


def _fit_1d_gaussian(
    *, asynchronous: bool, k0: int, steps: int = 500, term_a_weight: float = 1.0
) -> nn.Module:
    """Train on perturbed 1-D data ``x = x0 + std eps`` with ``x0 ~ N(MU, S0^2)``."""
    torch.manual_seed(0)
    sched = NoiseSchedule()
    std = sched.noise_to_signal(DELTA)  # the perturbation is exactly delta forward steps
    gen = torch.Generator().manual_seed(0)
    net = ResidualMLPScoreNet(x_dim=1, guidance_dim=0, hidden_dim=64)
    den = AsyncDiffusionDenoiser(network=net, schedule=sched, guidance_keys=(), delta=DELTA)
    loss_fn = ADMLoss(
        den, asynchronous=asynchronous, k0=k0, term_a_weight=term_a_weight, generator=gen
    )
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    lr_decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        x = MU + S0 * torch.randn(512, 1, generator=gen) + std * torch.randn(512, 1, generator=gen)
        loss = loss_fn(TensorDict({keys.LATENT: x}, [512]))["loss_adm"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        lr_decay.step()
    return net


def _max_eps_error(net: nn.Module, k: int, var0: float) -> float:
    """Max |eps_theta - eps*| on +-2 marginal std, ``eps* = -sqrt(1 - abar_k) score``."""
    ab = NoiseSchedule().abar64[k]
    mean, var = math.sqrt(ab) * MU, ab * var0 + 1 - ab  # closed-form Gaussian marginal
    xs = mean + math.sqrt(var) * torch.linspace(-2, 2, 41).unsqueeze(-1)
    eps_true = math.sqrt(1 - ab) * (xs - mean) / var
    with torch.no_grad():
        eps = net(xs, torch.full((41,), k))
    return (eps - eps_true).abs().max().item()


@pytest.mark.slow  # learning
def test_term_b_learns_the_clean_data_marginal_score_from_perturbed_data(one_thread):
    # k0 = K confines term A to k = K, so k in (delta, K) is fitted by term B alone. Since
    # std^2 = (1 - abar_delta) / abar_delta, the target is the marginal of CLEAN N(MU, S0^2).
    net = _fit_1d_gaussian(asynchronous=True, k0=500)
    for k in (80, 150, 300):
        assert _max_eps_error(net, k, S0**2) < 0.06, k  # |eps*| ~ 0.5-1.2 on this range


def test_plain_objective_learns_the_perturbed_data_marginal_score(one_thread):
    std2 = NoiseSchedule().noise_to_signal(DELTA) ** 2
    net = _fit_1d_gaussian(asynchronous=False, k0=1)
    for k in (45, 150, 300):
        assert _max_eps_error(net, k, S0**2 + std2) < 0.06, k


def test_term_b_alone_gives_tweedie_the_gaussian_posterior_mean(one_thread):
    # No clean data and no self-generated target: term B's score of the perturbed data,
    # read 20 steps above delta, must give E[x0 | x] = MU + S0^2 / (S0^2 + std^2) (x - MU).
    # (Read one step above delta it over-shrinks: 0.29 instead of 0.22 at the range's ends,
    # where term B's weight c_k^2 vanishes; docs/diffusion.md.)
    net = _fit_1d_gaussian(asynchronous=True, k0=1, term_a_weight=0.0)
    sched = NoiseSchedule()
    den = AsyncDiffusionDenoiser(
        network=net,
        schedule=sched,
        guidance_keys=(),
        delta=DELTA,
        sampler="tweedie",
        score_offset=20,
    )
    std2 = sched.noise_to_signal(DELTA) ** 2
    x = MU + math.sqrt(S0**2 + std2) * torch.linspace(-2, 2, 41).unsqueeze(-1)
    with torch.no_grad():
        out = den.denoise(x, None)
    expected = MU + S0**2 / (S0**2 + std2) * (x - MU)
    error, shrinkage = (out - expected).abs().max().item(), (x - expected).abs().max().item()
    assert error < shrinkage / 4, (error, shrinkage)  # measured 0.018 vs 0.22


# ------------------------------------------------------ where training mass goes
def _steps_of(loss: ADMLoss, n: int = 40_000) -> torch.Tensor:
    return loss.term_a_steps(n, torch.device("cpu"))


def test_term_a_can_start_above_delta_and_follows_a_new_delta():
    den = _denoiser(delta=12)
    loss = ADMLoss(den, k0="delta", generator=torch.Generator().manual_seed(0))
    k = _steps_of(loss)
    assert int(k.min()) == 13 and int(k.max()) == 500
    den.set_delta(40)
    assert int(_steps_of(loss).min()) == 41


def test_low_step_mixture_puts_its_share_on_the_visited_steps():
    den = _denoiser(delta=12)
    loss = ADMLoss(den, k0=1, low_step_fraction=0.5, generator=torch.Generator().manual_seed(0))
    k = _steps_of(loss)
    # P(k <= 12) = 0.5 + 0.5 * 12 / 500 = 0.512; 40k draws: std 0.0025, allow 4 std
    assert float((k <= 12).float().mean()) == pytest.approx(0.512, abs=0.01)
    assert set(k.unique().tolist()) == set(range(1, 501))  # every step keeps mass
    uniform = ADMLoss(den, k0=1, generator=torch.Generator().manual_seed(0))
    assert float((_steps_of(uniform) <= 12).float().mean()) == pytest.approx(0.024, abs=0.005)
