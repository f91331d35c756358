"""Wasserstein distances of the bisimulation metric (docs/method.md §3).

All functions are differentiable and give finite gradients at equal arguments: square roots
go through :func:`safe_sqrt` (value ``sqrt(max(x, 0))``, gradient ``0`` at ``x = 0``, a valid
subgradient of the distance) and the PSD matrix square root through an eigendecomposition with
a Sylvester-equation backward that never divides by an eigenvalue gap. The guards change
gradients only at the singular points, never the values.
"""

from __future__ import annotations

import torch
from torch import Tensor

from cadiff_torchrl._utils import check_finite

__all__ = [
    "diagonal_gaussian_w2",
    "diagonal_gaussian_w2_squared",
    "empirical_w1_1d",
    "gaussian_w2",
    "gaussian_w2_squared",
    "point_mass_w2",
    "psd_sqrt",
    "safe_sqrt",
    "sample_mean_cov",
    "sample_mean_std",
]


class _SafeSqrt(torch.autograd.Function):
    """``sqrt(max(x, 0))`` whose gradient is ``0`` (not ``inf``/``NaN``) where the value is 0."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        out = x.clamp_min(0).sqrt()
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (out,) = ctx.saved_tensors
        positive = out > 0
        safe_out = torch.where(positive, out, torch.ones_like(out))
        return torch.where(positive, grad * 0.5 / safe_out, torch.zeros_like(grad))


def safe_sqrt(x: Tensor) -> Tensor:
    """Elementwise ``sqrt(max(x, 0))`` with a zero gradient at 0 (no NaN at equal arguments)."""
    return _SafeSqrt.apply(x)


class _PSDSqrt(torch.autograd.Function):
    """Principal square root of a symmetric PSD matrix, ``(*batch, d, d)``.

    Backward solves the Sylvester equation ``S dX + dX S = dG`` of ``X = S^2`` in the eigenbasis:
    ``dX_ij = dG_ij / (sqrt(l_i) + sqrt(l_j))``. The denominator is a sum, not an eigenvalue
    gap, so repeated eigenvalues are fine; it is clamped at ``eps`` only for singular inputs.
    """

    @staticmethod
    def forward(ctx, mat: Tensor, eps: float) -> Tensor:
        sym = 0.5 * (mat + mat.mT)
        evals, evecs = torch.linalg.eigh(sym)
        roots = evals.clamp_min(0).sqrt()
        ctx.save_for_backward(roots, evecs)
        ctx.eps = eps
        return (evecs * roots.unsqueeze(-2)) @ evecs.mT

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        roots, evecs = ctx.saved_tensors
        grad_sym = 0.5 * (grad + grad.mT)
        rotated = evecs.mT @ grad_sym @ evecs
        denom = (roots.unsqueeze(-1) + roots.unsqueeze(-2)).clamp_min(ctx.eps)
        return evecs @ (rotated / denom) @ evecs.mT, None


def psd_sqrt(mat: Tensor, *, eps: float = 1e-12) -> Tensor:
    """Principal square root ``S^{1/2}`` of symmetric PSD matrices.

    Args:
        mat: ``(*batch, d, d)`` symmetric positive semi-definite matrices.
        eps: floor of ``sqrt(l_i) + sqrt(l_j)`` in the backward (gradient guard only).

    Returns:
        ``(*batch, d, d)`` with ``out @ out == mat`` (negative round-off eigenvalues clipped to 0).
    """
    _check_square(mat, "mat")
    return _PSDSqrt.apply(mat, eps)


def gaussian_w2_squared(mean1: Tensor, cov1: Tensor, mean2: Tensor, cov2: Tensor) -> Tensor:
    """Squared 2-Wasserstein distance between full-covariance Gaussians (Olkin & Pukelsheim 1982).

    ``W2^2 = |m1 - m2|^2 + tr(S1 + S2 - 2 (S2^{1/2} S1 S2^{1/2})^{1/2})``. The paper's eq.
    (2-Wasserstein) writes the last term as ``|S1^{1/2} - S2^{1/2}|_F^2``, which equals it only for
    commuting covariances (diagonal ones, the case the losses use) and is an upper bound otherwise;
    this function returns the exact value.

    Args:
        mean1: ``(*batch, d)``.
        cov1: ``(*batch, d, d)`` symmetric PSD.
        mean2: ``(*batch, d)``.
        cov2: ``(*batch, d, d)`` symmetric PSD.

    Returns:
        ``(*batch,)`` non-negative.
    """
    _check_gaussian(mean1, cov1, "1")
    _check_gaussian(mean2, cov2, "2")
    root2 = psd_sqrt(cov2)
    cross = psd_sqrt(root2 @ cov1 @ root2)
    trace = torch.diagonal(cov1 + cov2 - 2.0 * cross, dim1=-2, dim2=-1).sum(-1)
    return ((mean1 - mean2).pow(2).sum(-1) + trace).clamp_min(0)


def gaussian_w2(mean1: Tensor, cov1: Tensor, mean2: Tensor, cov2: Tensor) -> Tensor:
    """2-Wasserstein distance between full-covariance Gaussians, ``(*batch,)``.

    See :func:`gaussian_w2_squared` for shapes.
    """
    return safe_sqrt(gaussian_w2_squared(mean1, cov1, mean2, cov2))


def diagonal_gaussian_w2_squared(
    mean1: Tensor, std1: Tensor, mean2: Tensor, std2: Tensor
) -> Tensor:
    """Squared W2 between diagonal Gaussians: ``|m1 - m2|^2 + |s1 - s2|^2`` (docs/method.md §3).

    Args:
        mean1: ``(*batch, d)``.
        std1: ``(*batch, d)`` standard deviations (not variances), ``>= 0``.
        mean2: ``(*batch, d)``.
        std2: ``(*batch, d)``.

    Returns:
        ``(*batch,)``.
    """
    _check_same_shape(mean1=mean1, std1=std1, mean2=mean2, std2=std2)
    return (mean1 - mean2).pow(2).sum(-1) + (std1 - std2).pow(2).sum(-1)


def diagonal_gaussian_w2(mean1: Tensor, std1: Tensor, mean2: Tensor, std2: Tensor) -> Tensor:
    """W2 between diagonal Gaussians, ``(*batch,)``; finite gradients at equal arguments."""
    return safe_sqrt(diagonal_gaussian_w2_squared(mean1, std1, mean2, std2))


def point_mass_w2(x: Tensor, y: Tensor) -> Tensor:
    """W_p between point masses ``delta_x`` and ``delta_y``: the Euclidean distance ``|x - y|``.

    Args:
        x: ``(*batch, d)``.
        y: ``(*batch, d)``.

    Returns:
        ``(*batch,)``, with a zero (sub)gradient where ``x == y``.
    """
    _check_same_shape(x=x, y=y)
    return safe_sqrt((x - y).pow(2).sum(-1))


def sample_mean_std(samples: Tensor) -> tuple[Tensor, Tensor]:
    """Diagonal-Gaussian summary of samples along dim 0.

    Args:
        samples: ``(M, *batch, d)``.

    Returns:
        ``(mean, std)``, each ``(*batch, d)``; ``std`` uses the unbiased variance (``M - 1``) and
        is exactly 0 for ``M == 1`` (a point mass).
    """
    if samples.dim() < 2:
        raise ValueError(f"samples must have shape (M, *batch, d), got {tuple(samples.shape)}")
    mean = samples.mean(0)
    if samples.shape[0] == 1:
        return mean, torch.zeros_like(mean)
    var = (samples - mean).pow(2).sum(0) / (samples.shape[0] - 1)
    return mean, safe_sqrt(var)


def sample_mean_cov(samples: Tensor) -> tuple[Tensor, Tensor]:
    """Full-covariance Gaussian summary of samples along dim 0.

    Args:
        samples: ``(M, *batch, d)``.

    Returns:
        ``(mean (*batch, d), cov (*batch, d, d))``, unbiased; zero covariance for ``M == 1``.
    """
    if samples.dim() < 2:
        raise ValueError(f"samples must have shape (M, *batch, d), got {tuple(samples.shape)}")
    mean = samples.mean(0)
    centred = samples - mean
    denom = max(samples.shape[0] - 1, 1)
    cov = torch.einsum("m...i,m...j->...ij", centred, centred) / denom
    return mean, cov


def empirical_w1_1d(x: Tensor, y: Tensor) -> Tensor:
    """W1 between 1-D empirical distributions (uniform weights), ``int |F_x - F_y| dt``.

    Args:
        x: ``(*batch, n)`` samples of the first distribution.
        y: ``(*batch, m)`` samples of the second (``m`` may differ from ``n``).

    Returns:
        ``(*batch,)``; differentiable w.r.t. the sample positions.
    """
    if x.shape[:-1] != y.shape[:-1] or x.dim() == 0 or y.dim() == 0:
        raise ValueError(
            f"x and y must be (*batch, n) and (*batch, m) with equal batch, got "
            f"{tuple(x.shape)} and {tuple(y.shape)}"
        )
    _check_finite(x=x, y=y)
    xs, _ = torch.sort(x, dim=-1)
    ys, _ = torch.sort(y, dim=-1)
    grid, _ = torch.sort(torch.cat([x, y], dim=-1), dim=-1)
    left = grid[..., :-1].contiguous()
    cdf_x = torch.searchsorted(xs.detach().contiguous(), left.detach(), right=True) / x.shape[-1]
    cdf_y = torch.searchsorted(ys.detach().contiguous(), left.detach(), right=True) / y.shape[-1]
    widths = grid[..., 1:] - grid[..., :-1]
    return ((cdf_x - cdf_y).abs() * widths).sum(-1)


def _check_square(mat: Tensor, name: str) -> None:
    if mat.dim() < 2 or mat.shape[-1] != mat.shape[-2]:
        raise ValueError(f"{name} must have shape (*batch, d, d), got {tuple(mat.shape)}")


def _check_gaussian(mean: Tensor, cov: Tensor, tag: str) -> None:
    _check_finite(**{f"mean{tag}": mean, f"cov{tag}": cov})
    _check_square(cov, f"cov{tag}")
    if mean.shape != cov.shape[:-1]:
        raise ValueError(
            f"mean{tag} {tuple(mean.shape)} must be cov{tag}.shape[:-1] = {tuple(cov.shape[:-1])}"
        )


def _check_same_shape(**tensors: Tensor) -> None:
    _check_finite(**tensors)
    shapes = {name: tuple(t.shape) for name, t in tensors.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"arguments must share one shape (*batch, d), got {shapes}")
    if next(iter(shapes.values())) == ():
        raise ValueError(f"arguments must have shape (*batch, d), got scalars {shapes}")


def _check_finite(**tensors: Tensor) -> None:
    for name, t in tensors.items():
        check_finite(name, t)
