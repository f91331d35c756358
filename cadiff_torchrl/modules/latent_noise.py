"""How much observation noise the encoder passes into the latent (docs/method.md §2).

theta denoises ``s_tilde = zeta(window)``, so its ``delta`` must match the perturbation *in
latent units*, not the observation noise std. At training time there is no clean window,
but the observation-noise std is known. Re-perturbing the observed window with that std
and measuring the encoder's response estimates the latent noise:

    zeta(h + sigma * eps) - zeta(h)  ~  J(h) sigma eps,

which has the law of the real perturbation ``zeta(h) - zeta(h_clean) ~ J sigma eps'`` as
far as the encoder is locally linear over one noise scale (the Jacobian at the perturbed
window stands in for the one at the clean window). For a linear encoder the estimate is
exact in expectation (``tests/test_latent_noise.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from cadiff_torchrl._utils import check_int, check_number

__all__ = ["LatentNoiseEstimator", "latent_noise_response"]


def latent_noise_response(
    encoder: Callable[[Tensor], Tensor], window: Tensor, obs_noise_std: Tensor, noise: Tensor
) -> Tensor:
    """``zeta(h + sigma eps) - zeta(h)`` for windows ``h``, noise on observed channels only.

    Args:
        encoder: window ``(*batch, H, row_dim)`` -> latent ``(*batch, d)``.
        window: observed windows, rows ``[o, a_prev, valid]`` (``HistoryWindow`` layout).
        obs_noise_std: ``(obs_dim,)`` or scalar, the observation-noise std in the units the
            window holds (normalised observations).
        noise: standard normal, ``(*batch, H, obs_dim)``.

    Returns:
        ``(*batch, d)``: the encoder's response to one fresh draw of the observation noise.
    """
    obs_dim = noise.shape[-1]
    valid = window[..., -1:]  # padding rows hold no observation: leave them at zero
    bump = torch.zeros_like(window)
    bump[..., :obs_dim] = noise * obs_noise_std * valid
    return encoder(window + bump) - encoder(window)


class LatentNoiseEstimator(nn.Module):
    """Running estimate of the latent noise covariance (second moment of the response).

    The latent noise is anisotropic (on Pendulum-P most of its energy lies in the 3
    directions the clean latents span), while ADM assumes isotropic Gaussian noise;
    :meth:`whitening` gives the map under which it is isotropic (docs/diffusion.md).

    Args:
        latent_dim: width ``d`` of the latent.
        obs_noise_std: observation-noise std in normalised units, a float or one per
            observed dimension.
        momentum: weight of a new batch in the exponential moving average (1: no memory).
        max_rows: windows used per estimate (the first ``max_rows`` of the batch).

    Buffers: ``noise_cov`` ``(d, d)`` and ``num_updates`` (persistent: resumed runs continue
    the same estimate), ``obs_noise_std`` (not persistent: it comes from the config).

    Example:
        >>> est = LatentNoiseEstimator(latent_dim=2, obs_noise_std=0.1)
        >>> enc = lambda w: 2.0 * w[..., -1, :2]  # reads the last row's observation
        >>> window = torch.cat([torch.randn(256, 4, 2), torch.ones(256, 4, 1)], -1)
        >>> round(est.update(enc, window, obs_dim=2), 1)  # 2 * 0.1
        0.2
    """

    noise_cov: Tensor
    num_updates: Tensor
    obs_noise_std: Tensor

    def __init__(
        self,
        *,
        latent_dim: int,
        obs_noise_std: float | Sequence[float],
        momentum: float = 0.05,
        max_rows: int = 256,
    ) -> None:
        super().__init__()
        std = torch.as_tensor(obs_noise_std, dtype=torch.float32)
        if not bool(torch.isfinite(std).all()) or bool((std < 0).any()):
            raise ValueError(f"obs_noise_std must be finite and >= 0, got {obs_noise_std!r}")
        check_number("momentum", momentum, gt=0, le=1)
        check_int("max_rows", max_rows)
        check_int("latent_dim", latent_dim)
        self.register_buffer("obs_noise_std", std, persistent=False)
        self.register_buffer("noise_cov", torch.zeros(latent_dim, latent_dim))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.momentum = float(momentum)
        self.max_rows = max_rows

    @torch.no_grad()
    def update(
        self,
        encoder: Callable[[Tensor], Tensor],
        window: Tensor,
        *,
        obs_dim: int,
        generator: torch.Generator | None = None,
    ) -> float:
        """Fold one batch of windows ``(*batch, H, row_dim)`` into the estimate; return it."""
        rows = window.reshape(-1, *window.shape[-2:])[: self.max_rows]
        noise = torch.randn(
            (*rows.shape[:-1], obs_dim), generator=generator, device=rows.device, dtype=rows.dtype
        )
        return self.fold(latent_noise_response(encoder, rows, self.obs_noise_std.to(rows), noise))

    @torch.no_grad()
    def fold(self, response: Tensor) -> float:
        """Fold encoder responses ``(*batch, d)`` to one draw of the observation noise (e.g.
        :func:`latent_noise_response`) into the estimate; return it."""
        response = response.reshape(-1, response.shape[-1])
        if response.shape[-1] != self.noise_cov.shape[0]:
            raise ValueError(
                f"encoder output width {response.shape[-1]} != latent_dim {self.noise_cov.shape[0]}"
            )
        batch_cov = response.T @ response / response.shape[0]
        weight = 1.0 if int(self.num_updates) == 0 else self.momentum
        self.noise_cov.lerp_(batch_cov, weight)
        self.num_updates += 1
        return self.noise_std

    @property
    def noise_std(self) -> float:
        """Per-dim RMS of the latent noise, ``sqrt(tr(Sigma) / d)`` (NaN before any update)."""
        if int(self.num_updates) == 0:
            return float("nan")
        return float((self.noise_cov.trace() / self.noise_cov.shape[0]).sqrt())

    def top_share(self, k: int = 3) -> float:
        """Share of the noise energy in its top ``k`` principal directions (1/d*k: isotropic)."""
        eig = torch.linalg.eigvalsh(self.noise_cov.double()).flip(0)
        return float(eig[:k].sum() / eig.sum().clamp_min(1e-300))

    @torch.no_grad()
    def whitening(self, reg: float) -> tuple[Tensor, Tensor, float]:
        """``(W, W^-1, std_u)``: under ``u = W x`` the noise is isotropic, ``std_u`` per dim.

        ``W = sigma sqrt(1 + reg) (Sigma + reg sigma^2 I)^(-1/2)`` with ``sigma^2 = tr(Sigma)/d``:
        ``reg`` bounds the stretch of directions that carry almost no noise (``reg -> 0``:
        exact whitening; large ``reg``: ``W -> I``). ``std_u = sqrt(tr(W Sigma W^T) / d)``.
        """
        cov = self.noise_cov.double()
        d = cov.shape[0]
        sigma2 = cov.trace() / d
        if not float(sigma2) > 0:  # no noise reaches the latent (or no estimate yet)
            eye = torch.eye(d).to(self.noise_cov)
            return eye, eye.clone(), 0.0
        eig, vec = torch.linalg.eigh(cov + reg * sigma2 * torch.eye(d, dtype=cov.dtype))
        scale = (sigma2 * (1.0 + reg) / eig.clamp_min(1e-300)).sqrt()
        w = vec @ torch.diag(scale) @ vec.T
        w_inv = vec @ torch.diag(1.0 / scale) @ vec.T
        std_u = float((w @ cov @ w.T).trace().div(d).sqrt())
        return w.to(self.noise_cov), w_inv.to(self.noise_cov), std_u
