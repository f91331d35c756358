"""Diffusion noise schedule (docs/method.md §2): betas, cumulative products, forward kernels.

Convention: integer step ``k`` in ``{0, ..., K}``, 0 least noisy. Step 0 is the clean
data (``abar_0 = 1``), so every per-step buffer has ``K + 1`` entries indexed by ``k``
directly and ``betas[0] = 0``. Coefficients are computed in float64 and stored as
float32 buffers (improved-diffusion convention).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from cadiff_torchrl._utils import check_int

__all__ = ["NoiseSchedule"]

ScheduleKind = Literal["linear", "cosine"]


def _linear_betas(num_steps: int, beta_start: float, beta_end: float) -> Tensor:
    """Ho et al. (2020) linear betas for steps 1..K, float64, shape ``(K,)``."""
    return torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float64)


def _cosine_betas(num_steps: int, max_beta: float = 0.999) -> Tensor:
    """Nichol & Dhariwal (2021) cosine betas for steps 1..K, float64, shape ``(K,)``."""
    s = 0.008
    t = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    return (1 - f[1:] / f[:-1]).clamp(max=max_beta)


class NoiseSchedule(nn.Module):
    """Variance-preserving noise schedule ``q(x^k | x^0) = N(sqrt(abar_k) x^0, (1 - abar_k) I)``.

    Args:
        num_steps: ``K``, the number of diffusion steps (paper: 500).
        kind: ``"linear"`` (paper) or ``"cosine"``.
        beta_start: first linear beta; default ``1e-4 * 1000 / K`` (DDPM's range
            rescaled to ``K`` steps, as improved-diffusion does).
        beta_end: last linear beta; default ``0.02 * 1000 / K``.

    Buffers (float32, shape ``(K + 1,)``, index ``k``): ``betas``, ``alphas``,
    ``alphas_cumprod`` (``abar_k``, ``abar_0 = 1``), ``sqrt_alphas_cumprod``,
    ``sqrt_one_minus_alphas_cumprod``, ``posterior_variance``,
    ``posterior_mean_coef1`` (on ``x^0``), ``posterior_mean_coef2`` (on ``x^k``) of
    ``q(x^{k-1} | x^k, x^0)``; entries at ``k = 0`` of the posterior ones are 0.

    Example:
        >>> sched = NoiseSchedule(num_steps=500)
        >>> x0 = torch.zeros(4, 3)
        >>> xk = sched.add_noise(x0, torch.randn(4, 3), torch.full((4,), 100))
        >>> sched.delta_for_std(0.5)
        73
    """

    betas: Tensor
    alphas: Tensor
    alphas_cumprod: Tensor
    sqrt_alphas_cumprod: Tensor
    sqrt_one_minus_alphas_cumprod: Tensor
    posterior_variance: Tensor
    posterior_mean_coef1: Tensor
    posterior_mean_coef2: Tensor

    def __init__(
        self,
        *,
        num_steps: int = 500,
        kind: ScheduleKind = "linear",
        beta_start: float | None = None,
        beta_end: float | None = None,
    ) -> None:
        super().__init__()
        check_int("num_steps", num_steps)
        if kind == "linear":
            scale = 1000.0 / num_steps
            b0 = 1e-4 * scale if beta_start is None else float(beta_start)
            b1 = 0.02 * scale if beta_end is None else float(beta_end)
            if not 0.0 < b0 <= b1 < 1.0:
                raise ValueError(
                    f"need 0 < beta_start <= beta_end < 1, got beta_start={b0}, beta_end={b1}."
                )
            betas = _linear_betas(num_steps, b0, b1)
        elif kind == "cosine":
            betas = _cosine_betas(num_steps)
        else:
            raise ValueError(f"kind must be 'linear' or 'cosine', got {kind!r}.")
        self.num_steps = num_steps
        self.kind = kind
        self._register_coefficients(betas)

    def _register_coefficients(self, betas_1k: Tensor) -> None:
        betas = torch.cat([betas_1k.new_zeros(1), betas_1k])  # k = 0 is clean data
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, dim=0)
        abar_prev = torch.cat([abar.new_ones(1), abar[:-1]])
        one_minus = (1.0 - abar).clamp(min=1e-300)
        # posterior q(x^{k-1} | x^k, x^0) (Ho et al. 2020, eqs. 6-7)
        post_var = betas * (1.0 - abar_prev) / one_minus
        coef1 = betas * abar_prev.sqrt() / one_minus
        coef2 = (1.0 - abar_prev) * alphas.sqrt() / one_minus
        post_var[0] = coef1[0] = coef2[0] = 0.0
        buffers = {
            "betas": betas,
            "alphas": alphas,
            "alphas_cumprod": abar,
            "sqrt_alphas_cumprod": abar.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1.0 - abar).sqrt(),
            "posterior_variance": post_var,
            "posterior_mean_coef1": coef1,
            "posterior_mean_coef2": coef2,
        }
        for name, value in buffers.items():
            self.register_buffer(name, value.to(torch.float32))
        # float64 host copy for scalar-step math in the samplers (no tensor indexing).
        self.abar64: tuple[float, ...] = tuple(abar.tolist())

    # ------------------------------------------------------------------ checks
    def check_step(self, k: int, name: str = "k") -> int:
        """Validate a scalar step ``k`` in ``[0, K]`` and return it as an int."""
        return check_int(name, k, low=0, high=self.num_steps)

    def _gather(self, buf: Tensor, k: Tensor | int, like: Tensor) -> Tensor:
        """``buf[k]`` broadcast against ``like`` ``(*batch, dim)``; ``k`` int or ``(*batch,)``."""
        if isinstance(k, int):
            return buf[self.check_step(k)].to(like.dtype)
        return buf[k.long()].to(like.dtype).unsqueeze(-1)

    # ----------------------------------------------------------------- kernels
    def add_noise(self, x0: Tensor, noise: Tensor, k: Tensor | int) -> Tensor:
        """Sample ``q(x^k | x^0)`` with injected noise.

        ``x^k = sqrt(abar_k) x^0 + sqrt(1 - abar_k) noise`` (docs/method.md §2 forward kernel).

        Args:
            x0: clean input, shape ``(*batch, dim)``.
            noise: standard normal noise, shape ``(*batch, dim)``.
            k: steps, an int or a tensor of shape ``(*batch,)``.

        Returns:
            ``x^k``, shape ``(*batch, dim)``.
        """
        a = self._gather(self.sqrt_alphas_cumprod, k, x0)
        s = self._gather(self.sqrt_one_minus_alphas_cumprod, k, x0)
        return a * x0 + s * noise

    def transition_coefficients(self, j: Tensor | int, k: Tensor | int) -> tuple[Tensor, Tensor]:
        """Scale and std of ``q(x^k | x^j) = N(sqrt(abar_k/abar_j) x^j, (1 - abar_k/abar_j) I)``.

        Args:
            j: source steps (int or ``(*batch,)``), ``j <= k``.
            k: target steps (int or ``(*batch,)``).

        Returns:
            ``(sqrt(abar_k / abar_j), sqrt(1 - abar_k / abar_j))``, float32 tensors.
        """
        abar = self.alphas_cumprod.double()
        ratio = abar[k] / abar[j]  # docs/method.md §2, q(x^k | x^j)
        return ratio.sqrt().float(), (1.0 - ratio).clamp(min=0.0).sqrt().float()

    def add_noise_from(
        self, x_j: Tensor, j: Tensor | int, noise: Tensor, k: Tensor | int
    ) -> Tensor:
        """Sample ``q(x^k | x^j)`` for ``k >= j`` with injected noise (docs/method.md §2).

        Args:
            x_j: input at step ``j``, shape ``(*batch, dim)``.
            j: source step, int or ``(*batch,)``.
            noise: standard normal noise, shape ``(*batch, dim)``.
            k: target step, int or ``(*batch,)``, ``k >= j``.

        Returns:
            ``x^k``, shape ``(*batch, dim)``.
        """
        if isinstance(j, int) and isinstance(k, int):
            self.check_step(j, "j")
            self.check_step(k, "k")
            if k < j:
                raise ValueError(f"add_noise_from needs k >= j, got j={j}, k={k}.")
            scale, std = self.transition_coefficients(j, k)
            return scale.to(x_j.dtype) * x_j + std.to(x_j.dtype) * noise
        jt = torch.as_tensor(j, device=x_j.device).long().expand(x_j.shape[:-1])
        kt = torch.as_tensor(k, device=x_j.device).long().expand(x_j.shape[:-1])
        if not torch.compiler.is_compiling() and bool((kt < jt).any()):  # a value read
            raise ValueError("add_noise_from needs k >= j element-wise.")
        scale, std = self.transition_coefficients(jt, kt)
        return scale.unsqueeze(-1).to(x_j.dtype) * x_j + std.unsqueeze(-1).to(x_j.dtype) * noise

    def predict_x0(self, x_k: Tensor, eps: Tensor, k: Tensor | int) -> Tensor:
        """Invert :meth:`add_noise`: ``x^0 = (x^k - sqrt(1 - abar_k) eps) / sqrt(abar_k)`` (eq. 9).

        Args:
            x_k: noisy input, shape ``(*batch, dim)``.
            eps: noise (or its prediction), shape ``(*batch, dim)``.
            k: steps, int or ``(*batch,)``.

        Returns:
            ``x^0``, shape ``(*batch, dim)``.
        """
        a = self._gather(self.sqrt_alphas_cumprod, k, x_k)
        s = self._gather(self.sqrt_one_minus_alphas_cumprod, k, x_k)
        return (x_k - s * eps) / a

    # ------------------------------------------------------------------- delta
    def noise_to_signal(self, k: int) -> float:
        """``sqrt((1 - abar_k) / abar_k)``: perturbation std equivalent to step ``k``."""
        a = self.abar64[self.check_step(k)]
        return math.sqrt((1.0 - a) / a)

    def delta_for_std(self, std: float, data_std: float = 1.0) -> int:
        """The "auto" rule: the smallest ``delta`` with ``sqrt((1-abar)/abar) >= std / data_std``.

        docs/method.md §2.

        Args:
            std: perturbation std (>= 0, finite).
            data_std: data std the inputs are normalised by (> 0).

        Returns:
            ``delta`` in ``[0, K]``; 0 for ``std == 0``.
        """
        std, data_std = float(std), float(data_std)
        if not math.isfinite(std) or std < 0:
            raise ValueError(f"std must be a finite float >= 0, got {std!r}.")
        if not math.isfinite(data_std) or data_std <= 0:
            raise ValueError(f"data_std must be a finite float > 0, got {data_std!r}.")
        target = std / data_std
        for k in range(self.num_steps + 1):
            if self.noise_to_signal(k) >= target:
                return k
        raise ValueError(
            f"std/data_std={target:.4g} exceeds the schedule's largest noise-to-signal "
            f"ratio {self.noise_to_signal(self.num_steps):.4g}; use more steps or larger beta_end."
        )
