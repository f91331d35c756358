"""Tests for cadiff_torchrl.diffusion.schedule.NoiseSchedule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cadiff_torchrl.diffusion.schedule import NoiseSchedule


@pytest.fixture
def sched() -> NoiseSchedule:
    return NoiseSchedule(num_steps=500)


def test_linear_betas_golden_values(sched):
    # DDPM's 1e-4..0.02 over 1000 steps, rescaled to K=500: 2e-4..0.04 on k = 1..500.
    assert sched.betas[0].item() == 0.0
    assert sched.betas[1].item() == pytest.approx(2e-4, rel=1e-6)
    assert sched.betas[250].item() == pytest.approx(2e-4 + (0.04 - 2e-4) * 249 / 499, rel=1e-6)
    assert sched.betas[500].item() == pytest.approx(0.04, rel=1e-6)


def test_alphas_cumprod_golden_values(sched):
    betas = np.linspace(2e-4, 0.04, 500, dtype=np.float64)
    abar = np.concatenate([[1.0], np.cumprod(1.0 - betas)])
    for k, golden in [(0, 1.0), (1, 0.9998), (250, 0.07810849), (499, 3.923014e-05)]:
        assert sched.alphas_cumprod[k].item() == pytest.approx(golden, rel=1e-5)
        assert sched.alphas_cumprod[k].item() == pytest.approx(abar[k], rel=1e-6)
    assert sched.abar64[500] == pytest.approx(abar[500], rel=1e-12)  # float64 host copy


def test_buffers_are_float32_with_k_plus_one_entries(sched):
    for name in ("betas", "alphas_cumprod", "posterior_variance", "posterior_mean_coef1"):
        buf = getattr(sched, name)
        assert buf.dtype == torch.float32
        assert buf.shape == (501,)


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_alphas_cumprod_strictly_decreasing_in_open_unit_interval(kind):
    abar = NoiseSchedule(num_steps=500, kind=kind).alphas_cumprod[1:].double()
    assert bool(((abar > 0) & (abar < 1)).all())
    assert bool((abar[1:] < abar[:-1]).all())


def test_posterior_coefficients_match_closed_form(sched):
    k = 100
    ab, ab_prev, beta = sched.abar64[k], sched.abar64[k - 1], sched.betas[k].item()
    assert sched.posterior_variance[k].item() == pytest.approx(
        beta * (1 - ab_prev) / (1 - ab), 1e-5
    )
    assert sched.posterior_mean_coef1[k].item() == pytest.approx(
        beta * math.sqrt(ab_prev) / (1 - ab), 1e-5
    )
    assert sched.posterior_mean_coef2[k].item() == pytest.approx(
        (1 - ab_prev) * math.sqrt(1 - beta) / (1 - ab), 1e-5
    )


def test_add_noise_matches_closed_form_with_injected_noise(sched):
    x0, noise = torch.randn(6, 3), torch.randn(6, 3)
    k = torch.tensor([0, 1, 50, 250, 499, 500])
    out = sched.add_noise(x0, noise, k)
    ab = torch.tensor([sched.abar64[i] for i in k.tolist()], dtype=torch.float64).unsqueeze(-1)
    expected = ab.sqrt() * x0.double() + (1 - ab).sqrt() * noise.double()
    torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sched.add_noise(x0, noise, 0), x0)  # k = 0 is clean


def test_predict_x0_inverts_add_noise(sched):
    x0, noise = torch.randn(5, 4), torch.randn(5, 4)
    k = torch.tensor([1, 10, 100, 300, 450])
    torch.testing.assert_close(
        sched.predict_x0(sched.add_noise(x0, noise, k), noise, k), x0, rtol=1e-3, atol=1e-3
    )
    torch.testing.assert_close(
        sched.predict_x0(sched.add_noise(x0, noise, 37), noise, 37), x0, rtol=1e-4, atol=1e-4
    )


def test_add_noise_from_composes_to_marginal_moments(sched):
    gen = torch.Generator().manual_seed(3)
    n, x0, j, k = 200_000, 1.5, 50, 200
    x_j = sched.add_noise(torch.full((n, 1), x0), torch.randn(n, 1, generator=gen), j)
    x_k = sched.add_noise_from(x_j, j, torch.randn(n, 1, generator=gen), k)
    ab = sched.abar64[k]
    mean, var = math.sqrt(ab) * x0, 1 - ab
    # mean: sigma/sqrt(N); variance of a Gaussian sample variance: sqrt(2) sigma^2/sqrt(N)
    assert abs(x_k.mean().item() - mean) < 4 * math.sqrt(var) / math.sqrt(n)
    assert abs(x_k.var().item() - var) < 4 * math.sqrt(2) * var / math.sqrt(n)


def test_add_noise_from_accepts_tensor_steps_and_matches_int_path(sched):
    x, noise = torch.randn(3, 2), torch.randn(3, 2)
    by_int = sched.add_noise_from(x, 10, noise, 40)
    by_tensor = sched.add_noise_from(x, torch.full((3,), 10), noise, torch.full((3,), 40))
    torch.testing.assert_close(by_int, by_tensor)
    with pytest.raises(ValueError, match="k >= j"):
        sched.add_noise_from(x, 40, noise, 10)


def test_delta_for_std_monotone_zero_at_zero_and_smallest(sched):
    stds = [0.0, 0.01, 0.1, 0.3, 0.5, 1.0, 2.0]
    deltas = [sched.delta_for_std(s) for s in stds]
    assert deltas[0] == 0
    assert deltas == sorted(deltas) and len(set(deltas)) == len(deltas)
    for s, d in zip(stds[1:], deltas[1:], strict=True):
        assert sched.noise_to_signal(d) >= s > sched.noise_to_signal(d - 1)
    assert sched.delta_for_std(1.0, data_std=2.0) == sched.delta_for_std(0.5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_steps": 0}, "num_steps"),
        ({"kind": "quadratic"}, "kind"),
        ({"beta_start": 0.5, "beta_end": 0.1}, "beta_start"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NoiseSchedule(**kwargs)


def test_bad_delta_for_std_arguments_raise(sched):
    with pytest.raises(ValueError, match="std"):
        sched.delta_for_std(-0.1)
    with pytest.raises(ValueError, match="std"):
        sched.delta_for_std(float("nan"))
    with pytest.raises(ValueError, match="data_std"):
        sched.delta_for_std(0.1, data_std=0.0)
    with pytest.raises(ValueError, match="exceeds"):
        sched.delta_for_std(1e6)
    with pytest.raises(ValueError, match=r"k must be an int in \[0, 500\]"):
        sched.add_noise(torch.zeros(1, 1), torch.zeros(1, 1), 501)
