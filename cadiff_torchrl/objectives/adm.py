"""``ADMLoss``: the asynchronous diffusion objective (docs/method.md §2, paper eqs. 8-10).

Parameterisation: the network predicts the noise ``eps`` relative to ``x^0``
(``score = -eps / sqrt(1 - abar_k)``).

* Term A ("from the estimated clean input"): ``x_hat^0 = (x^delta - sqrt(1 - abar_delta)
  eps_hat) / sqrt(abar_delta)`` with ``eps_hat`` the network's stop-gradient prediction at
  ``delta`` (eq. 9); ``k ~ U{k0..K}``, ``x^k = sqrt(abar_k) x_hat^0 + sqrt(1 - abar_k) eps``;
  loss ``|eps_theta(x^k, tau y, k) - eps|^2`` (Ho et al. "simple" weighting).
* Term B ("from the perturbed input"): ``k ~ U{delta+1..K}``,
  ``x^k = sqrt(abar_k / abar_delta) x^delta + sigma_{k|delta} eps'`` with
  ``sigma_{k|delta}^2 = 1 - abar_k / abar_delta``. Denoising score matching on this
  kernel, weighted by ``sigma_{k|delta}^2``, is
  ``sigma_{k|delta}^2 |s_theta + eps' / sigma_{k|delta}|^2 = |c_k eps_theta - eps'|^2`` with
  ``c_k = sigma_{k|delta} / sqrt(1 - abar_k)`` in ``(0, 1]``. The target is unit-variance
  noise and the prediction is shrunk by ``c_k -> 0`` as ``k -> delta``, so nothing blows
  up near ``k = delta`` (the unweighted eps-target ``eps' / c_k`` would). The weighting
  changes no minimiser: it is still the score of ``p_k`` at every ``k``.

With ``asynchronous=False`` (the DMBP-style baseline) only the plain objective is
used: term B's kernel from step 0, i.e. the perturbed input is treated as clean data
(``k ~ U{1..K}``); the denoiser still starts its chain at its ``delta``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int, check_number
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser

__all__ = ["ADMLoss"]


def _as_key_tuple(value: NestedKey | Sequence[NestedKey]) -> tuple[NestedKey, ...]:
    """A single str key or a sequence of keys (each a str or a tuple of str)."""
    if isinstance(value, str):
        return (value,)
    return tuple(value)


class ADMLoss(LossModule):
    """Two-term asynchronous diffusion objective training ``denoiser.network``.

    Args:
        denoiser: the :class:`AsyncDiffusionDenoiser` whose network is trained; its
            ``in_keys`` give the default keys (x = ``in_keys[0]``, guidance = the rest)
            and its ``delta``, ``data_std`` and schedule define ``x^delta``.
        asynchronous: both terms (CaDiff) or the plain objective (DMBP baseline).
        k0: early-stopping step, term A draws ``k ~ U{k0..K}`` (default 1, the paper);
            ``"delta"`` is ``delta + 1``, re-read at every call. Term A's target is built
            from the network's own estimate ``x_hat^0``, so on the steps ``k <= delta`` it
            asks the network to agree with itself: on *unwhitened* Pendulum-P latents that
            self-reference made the denoiser worse the longer it trained, and ``"delta"``
            avoided it; with whitening both settings do about as well there, and on the
            synthetic manifold ``k0 = 1`` is clearly better (docs/diffusion.md).
        guidance_dropout: probability of replacing the guidance by the null token.
        low_step_fraction: share of term A's steps drawn from the steps the reverse chain
            visits, ``U{k0..max(k0, k*)}`` (``k*`` the denoiser's start step); the rest are
            ``U{k0..K}``. Every step keeps positive mass, so the minimiser (the score at
            every ``k``) is unchanged; 0 (default) is the uniform draw of the paper. It needs
            an int ``k0 <= k*`` to act; measured, it made denoising worse
            (docs/diffusion.md), so it stays off.
        term_a_weight: weight of term A in ``loss_adm`` (1: the paper). 0 drops it and its
            extra network call: term B alone learns the score of the perturbed data at every
            ``k > delta``, which is all the ``"tweedie"`` sampler reads (docs/diffusion.md).
        generator: RNG for steps, noise and the dropout mask (None: global RNG).

    Input keys (``set_keys(x=..., guidance=[...])``): ``x`` of shape
    ``(*batch, x_dim)`` and the guidance entries (concatenated on the last dim,
    detached). Output: TensorDict with ``loss_adm`` and detached diagnostics
    ``adm_term_a``, ``adm_term_b`` and ``adm_low_step_mse`` (term A's per-dim noise-prediction
    error on the draws with ``k <= denoiser.read_step``, the steps the sampler evaluates the
    network at, ``delta + 1`` included for ``"tweedie"``; 1 = predicts nothing).

    Example:
        >>> from tensordict import TensorDict
        >>> from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet
        >>> from cadiff_torchrl.diffusion.schedule import NoiseSchedule
        >>> net = ResidualMLPScoreNet(x_dim=4, guidance_dim=6)
        >>> den = AsyncDiffusionDenoiser(network=net, schedule=NoiseSchedule(), delta=10)
        >>> loss = ADMLoss(den)
        >>> td = TensorDict({"latent": torch.randn(8, 4),
        ...     "prev_state_denoised": torch.randn(8, 4), "prev_action": torch.randn(8, 2)}, [8])
        >>> loss(td)["loss_adm"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            x: the perturbed entry read as ``x^delta``.
            guidance: the guidance entries (a tuple of keys; a single str is one key).
        """

        x: NestedKey = keys.LATENT
        guidance: tuple[NestedKey, ...] = (keys.PREV_STATE_DENOISED, keys.PREV_ACTION)

    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        denoiser: AsyncDiffusionDenoiser,
        *,
        asynchronous: bool = True,
        k0: int | Literal["delta"] = 1,
        guidance_dropout: float = 0.5,
        low_step_fraction: float = 0.0,
        term_a_weight: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(denoiser, AsyncDiffusionDenoiser):
            raise TypeError(
                f"denoiser must be an AsyncDiffusionDenoiser, got {type(denoiser).__name__}."
            )
        num_steps = denoiser.schedule.num_steps
        if k0 != "delta":
            check_int('k0 (or "delta")', k0, low=1, high=num_steps)
        check_number("guidance_dropout", guidance_dropout, ge=0, le=1)
        self.low_step_fraction = check_number("low_step_fraction", low_step_fraction, ge=0, le=1)
        self.term_a_weight = check_number("term_a_weight", term_a_weight, ge=0)
        self.denoiser = denoiser
        self.asynchronous = bool(asynchronous)
        self.k0 = k0
        self.guidance_dropout = float(guidance_dropout)
        self.generator = generator
        self.set_keys(x=denoiser.in_keys[0], guidance=tuple(denoiser.in_keys[1:]))

    def set_keys(self, **kwargs) -> None:
        """Set ``x`` and/or ``guidance`` (see :class:`_AcceptedKeys`)."""
        if kwargs.get("guidance") is not None:
            kwargs["guidance"] = _as_key_tuple(kwargs["guidance"])
        super().set_keys(**kwargs)

    def _set_in_keys(self) -> None:
        self._in_keys = [self.tensor_keys.x, *self.tensor_keys.guidance]

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.x, *self.tensor_keys.guidance]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_adm", "adm_term_a", "adm_term_b", "adm_low_step_mse"]

    # ------------------------------------------------------------------ helpers
    def _randint(self, low: int, high: int, n: int, device: torch.device) -> Tensor:
        """``n`` steps uniform on ``{low, ..., high}``."""
        return torch.randint(low, high + 1, (n,), generator=self.generator, device=device)

    def term_a_steps(self, n: int, device: torch.device) -> Tensor:
        """Term A's ``n`` steps: a ``low_step_fraction`` mixture of ``U{k0..max(k0, k*)}`` and
        ``U{k0..K}`` (docs/method.md §2)."""
        top, k_star = self.denoiser.schedule.num_steps, self.denoiser.start_step
        low = self.term_a_min_step()
        if self.low_step_fraction == 0.0 or k_star < low:  # the paper's uniform draw
            return self._randint(low, top, n, device)
        k_low = self._randint(low, k_star, n, device)
        k_all = self._randint(low, top, n, device)
        pick_low = torch.rand(n, generator=self.generator, device=device) < self.low_step_fraction
        return torch.where(pick_low, k_low, k_all)

    def term_a_min_step(self) -> int:
        """The smallest step term A draws: ``k0``, or ``min(delta + 1, K)`` for ``"delta"``."""
        if self.k0 == "delta":
            return min(self.denoiser.delta + 1, self.denoiser.schedule.num_steps)
        return self.k0

    def _randn(self, like: Tensor) -> Tensor:
        return torch.randn(
            like.shape, generator=self.generator, device=like.device, dtype=like.dtype
        )

    def _read(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor | None]:
        x = tensordict.get(self.tensor_keys.x).detach()
        parts = [tensordict.get(k).detach() for k in self.tensor_keys.guidance]
        guidance = torch.cat(parts, dim=-1) if parts else None
        self.denoiser.check_inputs(x, guidance)
        n = x.shape[:-1].numel()
        g = None if guidance is None else guidance.reshape(n, -1)
        return x.reshape(n, x.shape[-1]), g

    def _term_b_inputs(self, x_src: Tensor, src_step: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(x^k, k, c_k, eps')`` for term B from ``x^{src}`` (``k ~ U{src+1..K}``)."""
        sched = self.denoiser.schedule
        k = self._randint(src_step + 1, sched.num_steps, x_src.shape[0], x_src.device)
        eps = self._randn(x_src)
        x_k = sched.add_noise_from(x_src, src_step, eps, k)  # q(x^k | x^delta), docs/method.md §2
        _, sigma_kd = sched.transition_coefficients(src_step, k)
        c_k = sigma_kd / sched.sqrt_one_minus_alphas_cumprod[k]  # sigma_{k|delta} / sigma_k
        return x_k, k, c_k.unsqueeze(-1), eps

    def _term_a_inputs(self, x_delta: Tensor, g: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """``(x^k, k, eps)`` for term A from the estimated clean input (eq. 9)."""
        den, sched = self.denoiser, self.denoiser.schedule
        n, delta = x_delta.shape[0], den.delta
        with torch.no_grad():  # eps_hat is a stop-gradient estimate
            eps_hat = den.network(x_delta, torch.full((), delta, device=x_delta.device), g)
            x0_hat = sched.predict_x0(x_delta, eps_hat, delta)
        k = self.term_a_steps(n, x_delta.device)
        eps = self._randn(x0_hat)
        return sched.add_noise(x0_hat, eps, k), k, eps

    # ------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``loss_adm = term A + term B`` (batch means) on ``tensordict``.

        Args:
            tensordict: batch of any shape ``[*B]`` holding the ``x`` and guidance keys.

        Returns:
            ``TensorDict`` (batch size ``[]``) with ``loss_adm``, ``adm_term_a``,
            ``adm_term_b``.
        """
        den = self.denoiser
        x, g = self._read(tensordict)
        n = x.shape[0]
        drop = torch.rand(n, generator=self.generator, device=x.device) < self.guidance_dropout
        top = den.schedule.num_steps
        if not self.asynchronous or (self.term_a_weight == 0.0 and den.delta < top):
            # term B alone: from step 0 (plain DDPM, the perturbed input read as clean data)
            # or from delta (no self-generated target)
            src = den.delta if self.asynchronous else 0
            xb, kb, cb, eps_b = self._term_b_inputs(den.to_diffusion(x, src), src)
            term_b = (cb * den.network(xb, kb, g, drop) - eps_b).pow(2).mean()
            term_a = x.new_zeros(())
            low_mse = x.new_zeros(())  # no term A
        elif den.delta >= top:  # empty k-range for term B
            xa, ka, eps_a = self._term_a_inputs(den.to_diffusion(x), g)
            err_a = (den.network(xa, ka, g, drop) - eps_a).pow(2)
            term_a, term_b = err_a.mean(), x.new_zeros(())
            low_mse = self._low_step_mse(err_a.detach(), ka)
        else:
            x_delta = den.to_diffusion(x)
            xa, ka, eps_a = self._term_a_inputs(x_delta, g)
            xb, kb, cb, eps_b = self._term_b_inputs(x_delta, den.delta)
            # one batched network call for both terms
            g2 = None if g is None else torch.cat([g, g])
            pred = den.network(
                torch.cat([xa, xb]), torch.cat([ka, kb]), g2, torch.cat([drop, drop])
            )
            err_a = (pred[:n] - eps_a).pow(2)
            term_a = err_a.mean()  # eq. 8, from x_hat^0
            term_b = (cb * pred[n:] - eps_b).pow(2).mean()  # eq. 10, sigma_{k|delta}^2-weighted
            low_mse = self._low_step_mse(err_a.detach(), ka)
        loss = self.term_a_weight * term_a + term_b
        return TensorDict(
            {
                "loss_adm": loss,
                "adm_term_a": term_a.detach(),
                "adm_term_b": term_b.detach(),
                "adm_low_step_mse": low_mse,
            },
            batch_size=[],
        )

    def _low_step_mse(self, err: Tensor, k: Tensor) -> Tensor:
        """Mean per-dim squared error over rows with ``k <= denoiser.read_step`` (the steps
        the sampler evaluates the network at; 0 when there are none)."""
        low = (k <= self.denoiser.read_step).to(err.dtype).unsqueeze(-1)
        return (err * low).sum() / (low.sum() * err.shape[-1]).clamp_min(1.0)
