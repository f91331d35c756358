"""The information ratio: how much of the clean signal a denoiser's output carries that its
noisy input did not, invariant to any affine rescaling (docs/recipe.md, "The information ratio").

An MSE ratio rewards shrinkage: when the clean signal carries a small part of a noisy
input's variance, multiplying the input toward its mean lowers the squared error a lot and
adds nothing a network's first layer could not do itself. The information ratio cannot be
won that way. For each clean dimension ``d`` it fits the best affine map (least squares,
with an intercept) from the whole denoised vector to ``x_d`` and takes the unexplained
fraction ``1 - R^2_d``; the ratio is the mean of those over the mean of the same fractions
for the noisy input:

    information_ratio = mean_d (1 - R^2_d(denoised -> x)) / mean_d (1 - R^2_d(noisy -> x))

1: the output explains the clean signal no better than an affine map of the input (any
affine denoiser, per-dimension shrinkage included, scores exactly 1); 0: it is the clean
signal up to an affine map; above 1: information was lost.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["features_information_ratio", "information_ratio", "unexplained_fraction"]


def unexplained_fraction(features: Tensor, target: Tensor) -> Tensor:
    """``1 - R^2`` per column of ``target`` ``(N, D)`` of the least-squares affine map from
    ``features`` ``(N, F)``, in float64; a constant target column counts as fully explained."""
    if features.ndim != 2 or target.ndim != 2 or features.shape[0] != target.shape[0]:
        raise ValueError(
            f"features and target: expected (N, F) and (N, D) with the same N, got "
            f"{tuple(features.shape)} and {tuple(target.shape)}"
        )
    if features.shape[0] <= features.shape[1] + 1:
        raise ValueError(
            f"features: expected more rows than columns + 1 (an affine fit), got "
            f"{tuple(features.shape)}"
        )
    f, y = features.double(), target.double()
    f = f - f.mean(0)
    y = y - y.mean(0)
    # gelsd (SVD), not the CPU default gelsy: gelsy's result moves in its last digits with
    # where its workspace lands in memory (the same inputs, 9 different answers in 16 calls)
    coef = torch.linalg.lstsq(f, y, driver="gelsd").solution
    residual = (y - f @ coef).pow(2).sum(0)
    total = y.pow(2).sum(0)
    return torch.where(total > 0, residual / total.clamp_min(1e-300), torch.zeros_like(total))


def information_ratio(denoised: Tensor, noisy: Tensor, clean: Tensor) -> float:
    """:func:`unexplained_fraction` of the clean signal from ``denoised``, over the same from
    ``noisy``, averaged over the clean dimensions; all three ``(N, D)`` (rows: samples)."""
    if denoised.shape != noisy.shape or noisy.shape != clean.shape:
        raise ValueError(
            f"denoised, noisy, clean: expected one shape, got {tuple(denoised.shape)}, "
            f"{tuple(noisy.shape)}, {tuple(clean.shape)}"
        )
    return features_information_ratio(denoised, noisy, clean)


def features_information_ratio(features: Tensor, noisy: Tensor, clean: Tensor) -> float:
    """:func:`information_ratio` of features of any width ``(N, F)`` (an encoder's latent,
    say): how much of the clean signal ``(N, D)`` they carry against the noisy input
    ``(N, D)`` they came from, by the same affine fits."""
    if noisy.shape != clean.shape:
        raise ValueError(
            f"noisy, clean: expected one shape, got {tuple(noisy.shape)}, {tuple(clean.shape)}"
        )
    before = unexplained_fraction(noisy, clean).mean()
    if before <= 1e-12:
        raise ValueError("noisy: explains the clean signal exactly (no noise to remove)")
    return float(unexplained_fraction(features, clean).mean() / before)
