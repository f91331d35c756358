"""Closed-form and empirical Wasserstein distances (docs/method.md §3)."""

from __future__ import annotations

import pytest
import torch

from cadiff_torchrl.metrics.wasserstein import (
    diagonal_gaussian_w2,
    diagonal_gaussian_w2_squared,
    empirical_w1_1d,
    gaussian_w2,
    gaussian_w2_squared,
    point_mass_w2,
    psd_sqrt,
    safe_sqrt,
    sample_mean_cov,
    sample_mean_std,
)


def _random_spd(gen: torch.Generator, *batch: int, d: int = 3) -> torch.Tensor:
    a = torch.randn(*batch, d, d, generator=gen, dtype=torch.float64)
    return a @ a.mT + 0.1 * torch.eye(d, dtype=torch.float64)


def test_psd_sqrt_squares_back_and_handles_repeated_eigenvalues():
    gen = torch.Generator().manual_seed(0)
    spd = _random_spd(gen, 4)
    root = psd_sqrt(spd)
    torch.testing.assert_close(root @ root, spd)
    eye = torch.eye(3, dtype=torch.float64).requires_grad_(True)
    psd_sqrt(4.0 * eye).trace().backward()
    # d tr(sqrt(4 E)) / dE at E = I: 4 * 1/2 (4 I)^{-1/2} = I (eigh's own backward is NaN here).
    torch.testing.assert_close(eye.grad, torch.eye(3, dtype=torch.float64))


def test_psd_sqrt_gradient_matches_finite_differences():
    gen = torch.Generator().manual_seed(1)
    spd = _random_spd(gen, d=3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m: psd_sqrt(0.5 * (m + m.mT)), (spd,))


def test_full_w2_is_cost_of_the_optimal_map_on_samples():
    # The optimal map T(x) = m2 + A (x - m1) pushes N1 to N2 and E|X - T(X)|^2 = W2^2.
    gen = torch.Generator().manual_seed(2)
    m1, m2 = (
        torch.randn(3, generator=gen, dtype=torch.float64),
        torch.randn(3, generator=gen, dtype=torch.float64),
    )
    s1, s2 = _random_spd(gen), _random_spd(gen)
    r1 = psd_sqrt(s1)
    r1_inv = torch.linalg.inv(r1)
    a = r1_inv @ psd_sqrt(r1 @ s2 @ r1) @ r1_inv
    torch.testing.assert_close(a @ s1 @ a, s2)
    n = 200_000
    x = m1 + torch.randn(n, 3, generator=gen, dtype=torch.float64) @ torch.linalg.cholesky(s1).mT
    cost = (x - (m2 + (x - m1) @ a.mT)).pow(2).sum(-1)
    expected = gaussian_w2_squared(m1, s1, m2, s2)
    # 5 sigma / sqrt(N) Monte-Carlo tolerance.
    assert abs(cost.mean() - expected) < 5 * cost.std() / n**0.5
    # The identity coupling (independent of the map) can only cost more.
    assert (
        gaussian_w2_squared(m1, s1, m2, s2)
        <= (m1 - m2).pow(2).sum() + (psd_sqrt(s1) - psd_sqrt(s2)).pow(2).sum() + 1e-12
    )


def test_full_w2_reduces_to_diagonal_form_for_diagonal_covariances():
    gen = torch.Generator().manual_seed(3)
    m1, m2 = torch.randn(2, 5, 4, generator=gen, dtype=torch.float64)
    s1, s2 = torch.rand(2, 5, 4, generator=gen, dtype=torch.float64)
    full = gaussian_w2_squared(m1, torch.diag_embed(s1**2), m2, torch.diag_embed(s2**2))
    torch.testing.assert_close(full, diagonal_gaussian_w2_squared(m1, s1, m2, s2))


def test_w2_is_symmetric_and_zero_iff_equal():
    gen = torch.Generator().manual_seed(4)
    m1, m2 = torch.randn(2, 6, 3, generator=gen, dtype=torch.float64)
    s1, s2 = _random_spd(gen, 6), _random_spd(gen, 6)
    torch.testing.assert_close(gaussian_w2(m1, s1, m2, s2), gaussian_w2(m2, s2, m1, s1))
    assert (gaussian_w2(m1, s1, m2, s2) > 1e-3).all()
    torch.testing.assert_close(
        gaussian_w2(m1, s1, m1, s1), torch.zeros(6, dtype=torch.float64), atol=1e-6, rtol=0
    )
    sd1, sd2 = torch.rand(2, 6, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(diagonal_gaussian_w2(m1, sd1, m1, sd1), torch.zeros(6, dtype=torch.float64))
    assert (diagonal_gaussian_w2(m1, sd1, m1, sd2) > 0).all()


def test_point_masses_give_euclidean_distance():
    x, y = torch.tensor([[0.0, 3.0]]), torch.tensor([[4.0, 0.0]])
    torch.testing.assert_close(point_mass_w2(x, y), torch.tensor([5.0]))
    zero = torch.zeros(1, 2)
    torch.testing.assert_close(diagonal_gaussian_w2(x, zero, y, zero), torch.tensor([5.0]))
    full = gaussian_w2(x, torch.zeros(1, 2, 2), y, torch.zeros(1, 2, 2))
    torch.testing.assert_close(full, torch.tensor([5.0]))


def test_gradients_are_finite_at_equal_arguments():
    m = torch.randn(4, 3, requires_grad=True)
    s = torch.rand(4, 3, requires_grad=True)
    cov = torch.eye(3).expand(4, 3, 3).clone().requires_grad_(True)
    zero_cov = torch.zeros(4, 3, 3, requires_grad=True)
    losses = [
        point_mass_w2(m, m.detach()).sum(),
        diagonal_gaussian_w2(m, s, m.detach(), s.detach()).sum(),
        gaussian_w2(m, cov, m.detach(), cov.detach()).sum(),
        gaussian_w2(m, zero_cov, m.detach(), zero_cov.detach()).sum(),
    ]
    for loss in losses:
        leaves = [t for t in (m, s, cov, zero_cov) if t.requires_grad]
        grads = torch.autograd.grad(loss, leaves, allow_unused=True)
        assert all(g is None or torch.isfinite(g).all() for g in grads)


def test_safe_sqrt_has_exact_value_and_gradient():
    x = torch.tensor([0.0, 4.0, -1e-9], requires_grad=True)
    y = safe_sqrt(x)
    torch.testing.assert_close(y, torch.tensor([0.0, 2.0, 0.0]))
    y.sum().backward()
    torch.testing.assert_close(x.grad, torch.tensor([0.0, 0.25, 0.0]))


def test_sample_summaries_match_moments_with_sampling_tolerance():
    gen = torch.Generator().manual_seed(5)
    n = 100_000
    samples = 2.0 + 3.0 * torch.randn(n, 2, generator=gen, dtype=torch.float64)
    mean, std = sample_mean_std(samples)
    # Mean: 5 sigma/sqrt(N) with sigma = 3. Std: its standard error is sigma/sqrt(2N).
    assert (mean - 2.0).abs().max() < 5 * 3.0 / n**0.5
    assert (std - 3.0).abs().max() < 5 * 3.0 / (2 * n) ** 0.5
    mean_c, cov = sample_mean_cov(samples)
    torch.testing.assert_close(mean_c, mean)
    torch.testing.assert_close(torch.diagonal(cov).sqrt(), std)
    single_mean, single_std = sample_mean_std(samples[:1])
    assert torch.equal(single_std, torch.zeros(2, dtype=torch.float64))
    assert torch.equal(single_mean, samples[0])


def test_empirical_w1_matches_known_values():
    # Shift by c: W1 = |c|; uniform {0, 1} vs {0}: W1 = 1/2.
    x = torch.tensor([[0.0, 1.0, 5.0], [1.0, 2.0, 3.0]])
    torch.testing.assert_close(empirical_w1_1d(x, x + 0.7), torch.tensor([0.7, 0.7]))
    torch.testing.assert_close(
        empirical_w1_1d(torch.tensor([0.0, 1.0]), torch.tensor([0.0])), torch.tensor(0.5)
    )
    gen = torch.Generator().manual_seed(6)
    a, b = torch.randn(2, 50, generator=gen)
    sorted_mean = (a.sort().values - b.sort().values).abs().mean()
    torch.testing.assert_close(empirical_w1_1d(a, b), sorted_mean)
    torch.testing.assert_close(empirical_w1_1d(a, b), empirical_w1_1d(b, a))


def test_bad_shapes_and_nan_raise():
    with pytest.raises(ValueError, match="one shape"):
        diagonal_gaussian_w2(
            torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 4)
        )
    with pytest.raises(ValueError, match="cov1 must have shape"):
        gaussian_w2(torch.zeros(3), torch.zeros(3, 2), torch.zeros(3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="NaN"):
        point_mass_w2(torch.tensor([float("nan")]), torch.zeros(1))
    with pytest.raises(ValueError, match="batch"):
        empirical_w1_1d(torch.zeros(2, 3), torch.zeros(3, 3))
