"""Tests for cadiff_torchrl.diffusion.samplers (DDIM, DDPM, SDEdit jump)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from cadiff_torchrl.diffusion.samplers import (
    ddim_sample,
    ddpm_sample,
    diffuse_forward,
    guided_eps,
    sampling_timesteps,
    tweedie_denoise,
)
from cadiff_torchrl.diffusion.schedule import NoiseSchedule

MU, SIGMA = 0.7, 0.4


class GaussianOracle(nn.Module):
    """Exact noise predictor for data ``N(MU, SIGMA^2)``: ``eps* = -sqrt(1 - abar_k) score``."""

    x_dim, guidance_dim = 1, 0

    def __init__(self, schedule: NoiseSchedule) -> None:
        super().__init__()
        self.abar = schedule.alphas_cumprod.double()
        self.scale = nn.Parameter(torch.ones(()))  # lets tests check gradients

    def forward(self, x: Tensor, k: Tensor, guidance=None, drop=None) -> Tensor:
        ab = self.abar[k.long()].unsqueeze(-1)
        var = ab * SIGMA**2 + 1 - ab
        return (self.scale * (1 - ab).sqrt() * (x.double() - ab.sqrt() * MU) / var).to(x.dtype)


def _marginal_samples(sched: NoiseSchedule, k: int, n: int, gen: torch.Generator) -> Tensor:
    x0 = MU + SIGMA * torch.randn(n, 1, generator=gen)
    return sched.add_noise(x0, torch.randn(n, 1, generator=gen), k)


@pytest.fixture
def sched() -> NoiseSchedule:
    return NoiseSchedule(num_steps=500)


def test_sampling_timesteps_are_even_strictly_decreasing_and_capped():
    assert sampling_timesteps(73, 2) == [73, 36, 0]
    assert sampling_timesteps(10, 5) == [10, 8, 6, 4, 2, 0]
    assert sampling_timesteps(3, 10) == [3, 2, 1, 0]  # capped at k*
    assert sampling_timesteps(0, 4) == [0]
    with pytest.raises(ValueError, match="num_sampling_steps"):
        sampling_timesteps(10, 0)


def test_ddpm_same_seed_identical_different_seed_different(sched):
    oracle, x = GaussianOracle(sched), torch.randn(64, 1)
    run = lambda s: ddpm_sample(  # noqa: E731
        oracle, sched, x, None, start_step=50, generator=torch.Generator().manual_seed(s)
    )
    torch.testing.assert_close(run(1), run(1), rtol=0, atol=0)
    assert (run(1) - run(2)).abs().max().item() > 1e-3


def test_ddim_is_deterministic(sched):
    oracle, x = GaussianOracle(sched), torch.randn(64, 1)
    a = ddim_sample(oracle, sched, x, None, start_step=50, num_steps=5)
    b = ddim_sample(oracle, sched, x, None, start_step=50, num_steps=5)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_ddpm_with_oracle_score_recovers_data_mean_and_std(sched):
    gen = torch.Generator().manual_seed(0)
    n, k_star = 10_000, 200
    out = ddpm_sample(
        GaussianOracle(sched),
        sched,
        _marginal_samples(sched, k_star, n, gen),
        None,
        start_step=k_star,
        generator=gen,
    )
    # full chain: Monte-Carlo error (sigma/sqrt(N); sqrt(2) sigma^2/sqrt(N) on the variance)
    assert abs(out.mean().item() - MU) < 5 * SIGMA / math.sqrt(n)
    assert abs(out.var().item() - SIGMA**2) < 5 * math.sqrt(2) * SIGMA**2 / math.sqrt(n)


def test_respaced_ddpm_recovers_mean_and_shrinks_std_less_with_more_steps(sched):
    # Respaced ancestral steps plug E[x0|x^k] into the posterior and lose Var[x0|x^k]:
    # the std is biased low for coarse chains (measured: 0.33 at 10 steps, 0.39 at 100).
    gen = torch.Generator().manual_seed(1)
    n, k_star = 10_000, 150
    stds = []
    for steps in (10, 50):
        out = ddpm_sample(
            GaussianOracle(sched),
            sched,
            _marginal_samples(sched, k_star, n, gen),
            None,
            start_step=k_star,
            num_steps=steps,
            generator=gen,
        )
        assert abs(out.mean().item() - MU) < 5 * SIGMA / math.sqrt(n)
        stds.append(out.std().item())
    assert 0.75 * SIGMA < stds[0] < stds[1] < SIGMA + 5 * SIGMA / math.sqrt(2 * n)


def test_ddim_with_oracle_score_recovers_data_mean_and_std(sched):
    gen = torch.Generator().manual_seed(2)
    n, k_star = 20_000, 300
    out = ddim_sample(
        GaussianOracle(sched),
        sched,
        _marginal_samples(sched, k_star, n, gen),
        None,
        start_step=k_star,
        num_steps=50,
    )
    # Monte-Carlo error plus a stated ODE-discretisation allowance of 0.01 (50 steps)
    assert abs(out.mean().item() - MU) < 5 * SIGMA / math.sqrt(n) + 0.01
    assert abs(out.std().item() - SIGMA) < 5 * SIGMA / math.sqrt(2 * n) + 0.01


def test_ddim_one_step_is_tweedie_posterior_mean(sched):
    oracle, x = GaussianOracle(sched), torch.randn(8, 1)
    k = 40
    out = ddim_sample(oracle, sched, x, None, start_step=k, num_steps=1)
    ab = sched.abar64[k]
    # E[x0 | x^k] for Gaussian data: MU + SIGMA^2 sqrt(ab) (x - sqrt(ab) MU) / (ab SIGMA^2 + 1 - ab)
    expected = MU + SIGMA**2 * math.sqrt(ab) * (x - math.sqrt(ab) * MU) / (ab * SIGMA**2 + 1 - ab)
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-5)


def test_no_autograd_graph_by_default_and_graph_when_asked(sched):
    oracle = GaussianOracle(sched)
    x = torch.randn(4, 1, requires_grad=True)
    for fn in (ddim_sample, ddpm_sample):
        out = fn(oracle, sched, x, None, start_step=20, num_steps=3)
        assert not out.requires_grad and out.grad_fn is None
        out = fn(oracle, sched, x, None, start_step=20, num_steps=3, requires_grad=True)
        (gx,) = torch.autograd.grad(out.sum(), x)
        assert gx.abs().min().item() > 0.0


def test_ddpm_injected_noise_shape_is_checked_and_used(sched):
    oracle, x = GaussianOracle(sched), torch.randn(4, 1)
    noise = torch.randn(3, 4, 1)
    a = ddpm_sample(oracle, sched, x, None, start_step=9, num_steps=3, noise=noise)
    b = ddpm_sample(oracle, sched, x, None, start_step=9, num_steps=3, noise=noise)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="noise must have shape"):
        ddpm_sample(oracle, sched, x, None, start_step=9, num_steps=3, noise=noise[:2])


def test_guided_eps_combines_conditional_and_unconditional():
    calls = []

    def net(x, k, guidance=None, drop=None):
        calls.append(x.shape[0])
        g = guidance if drop is None else torch.where(drop[:, None], 0.0, guidance)
        return x + g

    x, g = torch.ones(3, 1), torch.full((3, 1), 2.0)
    out = guided_eps(net, x, 5, g, guidance_weight=0.5)
    torch.testing.assert_close(out, 1.5 * (x + g) - 0.5 * x)
    assert calls == [6]  # one batched call for both branches
    torch.testing.assert_close(guided_eps(net, x, 5, g, 0.0), x + g)


def test_diffuse_forward_is_identity_at_delta_and_matches_kernel_otherwise(sched):
    x, noise = torch.randn(5, 2), torch.randn(5, 2)
    assert diffuse_forward(sched, x, 10, 10) is x
    torch.testing.assert_close(
        diffuse_forward(sched, x, 10, 60, noise=noise), sched.add_noise_from(x, 10, noise, 60)
    )


class StepRecorder(nn.Module):
    """Wraps a network and records the steps it is evaluated at."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net, self.x_dim, self.guidance_dim, self.steps = net, net.x_dim, net.guidance_dim, []

    def forward(self, x, k, guidance=None, drop=None):
        self.steps.extend(torch.as_tensor(k).reshape(-1).tolist())
        return self.net(x, k, guidance, drop)


def _posterior_mean(sched: NoiseSchedule, x: Tensor, delta: int) -> Tensor:
    ab = sched.abar64[delta]
    return MU + SIGMA**2 * math.sqrt(ab) * (x - math.sqrt(ab) * MU) / (ab * SIGMA**2 + 1 - ab)


def test_tweedie_with_oracle_score_is_the_posterior_mean(sched):
    oracle, delta = GaussianOracle(sched), 40
    x = _marginal_samples(sched, delta, 16, torch.Generator().manual_seed(0))
    exact = tweedie_denoise(oracle, sched, x, None, delta=delta, score_step=delta)
    torch.testing.assert_close(exact, _posterior_mean(sched, x, delta), rtol=1e-4, atol=1e-5)
    # one step above delta: the score of a slightly wider marginal, close but not equal
    above = tweedie_denoise(oracle, sched, x, None, delta=delta, score_step=delta + 1)
    gap = (above - exact).abs().max().item()
    assert 0 < gap < 0.01
    far = tweedie_denoise(oracle, sched, x, None, delta=delta, score_step=delta + 200)
    assert (far - exact).abs().max().item() > 10 * gap
    with pytest.raises(ValueError, match="score_step"):
        tweedie_denoise(oracle, sched, x, None, delta=delta, score_step=delta - 1)


def test_ddim_end_step_evaluates_only_above_it_and_returns_the_last_x0_estimate(sched):
    assert sampling_timesteps(500, 3, 57) == [500, 352, 205, 57]
    assert sampling_timesteps(60, 10, 57) == [60, 59, 58, 57]
    assert sampling_timesteps(57, 3, 57) == [57]
    rec = StepRecorder(GaussianOracle(sched))
    x = torch.randn(8, 1, generator=torch.Generator().manual_seed(1))
    out = ddim_sample(rec, sched, x, None, start_step=500, num_steps=3, end_step=57)
    assert rec.steps == [500, 352, 205]
    # by hand: DDIM 500 -> 352 -> 205, then the x0 estimate at 205 (no step to 0)
    oracle, abar, y = GaussianOracle(sched), sched.abar64, x
    for k, k_prev in ((500, 352), (352, 205)):
        eps = oracle(y, torch.full((), k))
        x0 = (y - math.sqrt(1 - abar[k]) * eps) / math.sqrt(abar[k])
        y = math.sqrt(abar[k_prev]) * x0 + math.sqrt(1 - abar[k_prev]) * eps
    eps = oracle(y, torch.full((), 205))
    expected = (y - math.sqrt(1 - abar[205]) * eps) / math.sqrt(abar[205])
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-5)
    full = ddim_sample(oracle, sched, x, None, start_step=500, num_steps=3)
    assert not torch.allclose(out, full)  # without end_step the chain runs on to 0


def test_ddim_projects_every_x0_estimate_and_lands_on_the_projected_support(sched):
    oracle, x = (
        GaussianOracle(sched),
        torch.randn(256, 1, generator=torch.Generator().manual_seed(2)),
    )
    free = ddim_sample(oracle, sched, x, None, start_step=500, num_steps=3)
    assert ((free < 0.65) | (free > 0.75)).float().mean() > 0.3  # most samples leave the box
    box = ddim_sample(
        oracle,
        sched,
        x,
        None,
        start_step=500,
        num_steps=3,
        project_x0=lambda x0: x0.clamp(0.65, 0.75),
    )
    # the last step lands on a projected x0 (abar_0 = 1)
    assert box.min() >= 0.65 - 1e-6 and box.max() <= 0.75 + 1e-6
    assert box.std() > 0.01  # not collapsed to one value
