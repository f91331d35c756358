"""Latent-noise estimate and whitening (docs/method.md §2)."""

from __future__ import annotations

import math

import pytest
import torch

from cadiff_torchrl import LatentNoiseEstimator
from cadiff_torchrl.modules.latent_noise import latent_noise_response

OBS, H, D = 3, 4, 5


def _windows(n: int, valid_rows: int = H, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, H, OBS, generator=g)
    act = torch.randn(n, H, 1, generator=g)
    valid = torch.zeros(n, H, 1)
    valid[:, H - valid_rows :] = 1.0
    return torch.cat([obs * valid, act * valid, valid], -1)


class _LinearEncoder(torch.nn.Module):
    """``z = A vec(observations of the window)``: Jacobian ``A`` everywhere."""

    def __init__(self) -> None:
        super().__init__()
        self.A = torch.randn(D, H * OBS, generator=torch.Generator().manual_seed(1)) * 0.3

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return window[..., :OBS].reshape(*window.shape[:-2], H * OBS) @ self.A.T


def test_response_of_a_linear_encoder_has_its_jacobian_covariance():
    enc, sigma = _LinearEncoder(), torch.tensor([0.1, 0.2, 0.05])
    est = LatentNoiseEstimator(latent_dim=D, obs_noise_std=sigma.tolist(), max_rows=20_000)
    est.update(enc, _windows(20_000), obs_dim=OBS, generator=torch.Generator().manual_seed(2))
    s = sigma.repeat(H)  # per input coordinate of vec(window)
    exact = enc.A @ torch.diag(s**2) @ enc.A.T  # J Sigma_obs J^T
    # 20k samples: relative error of each second moment ~ sqrt(2 / 20k) = 1 %; allow 5 %
    scale = exact.diagonal().max()
    assert (est.noise_cov - exact).abs().max() < 0.05 * scale
    assert est.noise_std == pytest.approx(math.sqrt(exact.trace() / D), rel=0.03)


def test_padding_rows_are_not_perturbed():
    enc = _LinearEncoder()
    window = _windows(64, valid_rows=1)
    noise = torch.randn(64, H, OBS)
    response = latent_noise_response(enc, window, torch.tensor(0.1), noise)
    only_last = torch.zeros_like(noise)
    only_last[:, -1] = noise[:, -1]
    expected = latent_noise_response(enc, window, torch.tensor(0.1), only_last)
    torch.testing.assert_close(response, expected)


def test_moving_average_tracks_a_changing_encoder():
    enc = _LinearEncoder()
    est = LatentNoiseEstimator(latent_dim=D, obs_noise_std=0.1, momentum=0.5, max_rows=4096)
    windows = _windows(4096)
    first = est.update(enc, windows, obs_dim=OBS)
    enc.A *= 2.0
    for _ in range(12):
        last = est.update(enc, windows, obs_dim=OBS)
    assert last == pytest.approx(2 * first, rel=0.05)


def test_whitening_makes_the_noise_isotropic():
    enc = _LinearEncoder()
    est = LatentNoiseEstimator(latent_dim=D, obs_noise_std=0.1, max_rows=20_000)
    est.update(enc, _windows(20_000), obs_dim=OBS)
    w, w_inv, std_u = est.whitening(reg=1e-6)
    cov_u = w @ est.noise_cov @ w.T
    torch.testing.assert_close(cov_u, std_u**2 * torch.eye(D), atol=1e-4 * std_u**2, rtol=0)
    torch.testing.assert_close(w @ w_inv, torch.eye(D), atol=1e-5, rtol=0)
    assert std_u == pytest.approx(est.noise_std, rel=1e-3)
    w_reg, _, _ = est.whitening(reg=1e6)  # a huge ridge: no whitening at all
    torch.testing.assert_close(w_reg, torch.eye(D), atol=1e-3, rtol=0)


def test_estimator_state_survives_a_state_dict_round_trip():
    est = LatentNoiseEstimator(latent_dim=D, obs_noise_std=0.1)
    assert math.isnan(est.noise_std)
    est.update(_LinearEncoder(), _windows(256), obs_dim=OBS)
    other = LatentNoiseEstimator(latent_dim=D, obs_noise_std=0.1)
    other.load_state_dict(est.state_dict())
    assert other.noise_std == est.noise_std
    assert "obs_noise_std" not in est.state_dict()  # from the config, not persistent


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"latent_dim": 0, "obs_noise_std": 0.1}, "latent_dim"),
        ({"latent_dim": 2, "obs_noise_std": -0.1}, "obs_noise_std"),
        ({"latent_dim": 2, "obs_noise_std": 0.1, "momentum": 0.0}, "momentum"),
        ({"latent_dim": 2, "obs_noise_std": 0.1, "max_rows": 0}, "max_rows"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LatentNoiseEstimator(**kwargs)


def test_an_encoder_that_ignores_the_observations_gives_identity_whitening():
    est = LatentNoiseEstimator(latent_dim=D, obs_noise_std=0.1)
    est.update(lambda w: torch.zeros(*w.shape[:-2], D), _windows(64), obs_dim=OBS)
    w, w_inv, std_u = est.whitening(reg=0.1)
    assert std_u == 0.0 and torch.equal(w, torch.eye(D)) and torch.equal(w_inv, torch.eye(D))
