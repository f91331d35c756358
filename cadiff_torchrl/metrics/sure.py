"""Stein's unbiased risk estimate (SURE): a denoiser's squared error from noisy data alone.

For ``y = x + sigma * eps`` with ``eps ~ N(0, I)`` and ``sigma`` known (one value or one per
dimension), and a weakly differentiable denoiser ``f``,

    SURE(y) = ||f(y) - y||^2 - sum_i sigma_i^2 + 2 sum_i sigma_i^2 df_i/dy_i

has ``E[SURE(y)] = E||f(y) - x||^2``: no clean ``x`` is needed (Stein 1981). The divergence
is estimated by Monte Carlo with a finite difference along a random probe ``b``
(Ramani, Blu & Unser 2008): ``sum_i sigma_i^2 df_i/dy_i ~ (sigma^2 * b) . (f(y + tau b) - f(y))
/ tau``. The probe's entries are +-1 (Rademacher): its estimate's variance comes from the
Jacobian's off-diagonal entries only, so a denoiser that acts on each sample (a batch of
rewards: a diagonal Jacobian) gets its divergence exactly, where a Gaussian probe would add
a relative error of about ``2 sqrt(2 / N)`` to the ratio (0.09 on 1,000 rewards).

Divided by ``sum_i sigma_i^2`` (the input's own expected squared error) it is the
denoiser's MSE ratio, the number a clean-copy diagnostic measures as
``MSE(f(y), x) / MSE(y, x)``: below 1, ``f`` moves its input toward the clean value.

A stochastic ``f`` (a sampler that draws noise) must be made a function of ``y`` first: call it
with one fixed generator for every evaluation of a SURE (the estimate is then that of the
denoiser with that draw).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from cadiff_torchrl._utils import check_number

__all__ = ["sure", "sure_ratio", "sure_terms"]


def sure(
    denoise: Callable[[Tensor], Tensor],
    y: Tensor,
    noise_std: float | Tensor,
    *,
    tau: float = 1e-3,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """``(SURE summed over every element of y, sum of sigma^2 over them)``.

    Args:
        denoise: ``f``, elementwise-shaped: ``f(y).shape == y.shape``.
        y: the noisy input, any shape; ``noise_std`` broadcasts against it (one value, or
            one per last dimension).
        noise_std: the known std of the Gaussian noise in ``y``'s units, > 0.
        tau: the finite difference's step, relative to the largest std.
        generator: draws the divergence probe (default: the global RNG).
    """
    risk, var = sure_terms(denoise, y, noise_std, tau=tau, generator=generator)
    return risk.sum(), var.sum()


def sure_terms(
    denoise: Callable[[Tensor], Tensor],
    y: Tensor,
    noise_std: float | Tensor,
    *,
    tau: float = 1e-3,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """:func:`sure`'s terms element by element, ``(risk, sigma^2)``, both of ``y``'s shape:
    each element's risk is an unbiased estimate of its own squared error (with the probe's
    divergence), so their spread gives the sum's standard error."""
    sigma = torch.as_tensor(noise_std, dtype=y.dtype, device=y.device)
    if not bool((sigma > 0).all()):
        raise ValueError(f"noise_std: expected > 0 (a known Gaussian std), got {noise_std}")
    check_number("tau", tau, gt=0)
    var = sigma.expand_as(y) ** 2
    step = tau * float(sigma.max())
    probe = torch.randint(0, 2, y.shape, generator=generator).to(y) * 2 - 1  # +-1
    fy = denoise(y)
    if fy.shape != y.shape:
        raise ValueError(
            f"denoise: expected an output of shape {tuple(y.shape)}, got {tuple(fy.shape)}"
        )
    divergence = var * probe * (denoise(y + step * probe) - fy) / step
    return (fy - y).pow(2) - var + 2.0 * divergence, var


def sure_ratio(
    denoise: Callable[[Tensor], Tensor],
    y: Tensor,
    noise_std: float | Tensor,
    **kwargs,
) -> float:
    """SURE over the input's own expected squared error: the denoiser's estimated MSE ratio
    (< 1: it moves ``y`` toward the clean value; 1: the identity's)."""
    risk, noise = sure(denoise, y, noise_std, **kwargs)
    return float(risk / noise)
