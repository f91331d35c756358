"""How far generated samples lie from the data they should resemble."""

from __future__ import annotations

import torch

__all__ = ["nearest_neighbour_ratio"]


def nearest_neighbour_ratio(samples: torch.Tensor, data: torch.Tensor) -> torch.Tensor:
    """How far samples lie from the data, relative to how far the data lie from each other.

    ``data`` ``(N, d)`` is split into a reference half (even rows) and a held-out half (odd
    rows); ``samples`` ``(N, d)`` are paired with the data row by row and only the held-out
    rows' samples are read. Returns ``mean_i min_j |s_i - z_ref_j| / mean_i min_j |z_i -
    z_ref_j|`` over the held-out ``i``: about 1 when each sample lies as close to the data as a
    real held-out point, well above 1 for samples off the data (an untrained network's). A
    norm ratio cannot fail that way: samples projected onto the latent's sphere have the
    latents' norm whatever they are."""
    if samples.shape != data.shape or data.dim() != 2 or data.shape[0] < 2:
        raise ValueError(
            f"samples and data must both be (N >= 2, d), got {tuple(samples.shape)} and "
            f"{tuple(data.shape)}"
        )
    reference, held_out = data[0::2], data[1::2]
    sample_distance = torch.cdist(samples[1::2], reference).min(-1).values.mean()
    data_distance = torch.cdist(held_out, reference).min(-1).values.mean()
    return sample_distance / data_distance.clamp_min(1e-8)
