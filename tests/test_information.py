"""The information ratio on jointly Gaussian data, where the answer is known: an affine map of
the noisy input scores exactly 1 (shrinkage cannot pass for denoising), any function of the
noisy input alone scores at least 1 (E[x | y] is affine there), averaging in a second
independent view roughly halves the unexplained fraction, the clean signal scores 0."""

from __future__ import annotations

import pytest
import torch

from cadiff_torchrl.metrics.information import (
    features_information_ratio,
    information_ratio,
    unexplained_fraction,
)

N, D, SIGMA = 20_000, 4, 1.0


def _data(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    clean = torch.randn(N, D, generator=g) @ torch.randn(D, D, generator=g)  # correlated dims
    noisy = clean + SIGMA * torch.randn(N, D, generator=g)
    second = clean + SIGMA * torch.randn(N, D, generator=g)  # another independent view
    return clean, noisy, second


def test_affine_maps_and_shrinkage_score_exactly_one_and_the_clean_signal_zero():
    clean, noisy, _ = _data()
    mean, gain = noisy.mean(0), 1 - SIGMA**2 / noisy.var(0)  # per-dimension Wiener shrinkage
    shrunk = mean + gain * (noisy - mean)
    mixed = noisy @ torch.randn(D, D) + 1.0  # any invertible affine map
    assert information_ratio(shrunk, noisy, clean) == pytest.approx(1.0, abs=1e-6)
    assert information_ratio(mixed, noisy, clean) == pytest.approx(1.0, abs=1e-6)
    assert information_ratio(clean, noisy, clean) == pytest.approx(0.0, abs=1e-9)
    # the MSE ratio of the same shrinkage is far below 1: it is what the ratio guards against
    assert (shrunk - clean).pow(2).mean() / (noisy - clean).pow(2).mean() < 0.9


def test_an_untrained_network_of_the_noisy_input_gains_nothing():
    """The diagnostic can fail: a random network of the input alone cannot beat 1 here."""
    clean, noisy, _ = _data(1)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(D, 64), torch.nn.Tanh(), torch.nn.Linear(64, D))
    with torch.no_grad():
        out = net(noisy)
    assert information_ratio(out, noisy, clean) >= 0.99


def test_a_second_independent_view_scores_the_closed_form():
    clean, noisy, second = _data(2)
    got = information_ratio((noisy + second) / 2, noisy, clean)
    assert 0.45 < got < 0.65  # 0.55 on this draw: averaging halves the noise variance
    frac = unexplained_fraction(noisy, clean)
    assert bool((frac > 0).all() and (frac < 1).all())


def test_features_of_another_width_score_what_they_carry():
    """An encoder's latent is wider than the observation: features that are the clean
    signal score 0, features unrelated to it about 1 / (the noisy input's 1 - R^2)."""
    clean, noisy, second = _data(4)
    unrelated = torch.randn(N, 16, generator=torch.Generator().manual_seed(5))
    base = float(unexplained_fraction(noisy, clean).mean())
    both = torch.cat([noisy, second, unrelated], -1)
    assert features_information_ratio(torch.cat([clean, unrelated], -1), noisy, clean) < 1e-9
    assert features_information_ratio(unrelated, noisy, clean) == pytest.approx(1 / base, rel=0.01)
    assert features_information_ratio(both, noisy, clean) < 0.65  # two views: less unexplained
    with pytest.raises(ValueError, match="noisy, clean"):
        features_information_ratio(unrelated, noisy[:, :2], clean)


def test_the_same_inputs_give_the_same_bytes_wherever_memory_lands():
    """A logged diagnostic reproduces bit for bit: the least squares must not depend on
    where its workspace is allocated (the CPU default driver, gelsy, does)."""
    g = torch.Generator().manual_seed(3)
    clean = torch.randn(800, 11, generator=g, dtype=torch.float64)
    noisy = clean + 0.5 * torch.randn(800, 11, generator=g, dtype=torch.float64)
    answers, held = set(), []
    for i in range(16):
        held.append(torch.empty(7 * i + 1, dtype=torch.float64))  # shift later allocations
        answers.add(unexplained_fraction(noisy.clone(), clean.clone()).numpy().tobytes())
    assert len(answers) == 1


def test_bad_shapes_are_refused_naming_the_arguments():
    clean, noisy, _ = _data()
    with pytest.raises(ValueError, match="denoised, noisy, clean"):
        information_ratio(noisy[:, :2], noisy, clean)
    with pytest.raises(ValueError, match="features"):
        unexplained_fraction(noisy[:3], clean[:3])
    with pytest.raises(ValueError, match="noisy: explains"):
        information_ratio(clean, clean, clean)
