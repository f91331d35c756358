"""Reverse chains from a perturbed input at step ``k*`` down to 0 (docs/method.md §2, sampling).

One algorithm per function (diffusers style): :func:`ddim_sample` (deterministic,
Song et al. 2021, eta = 0) and :func:`ddpm_sample` (ancestral, Ho et al. 2020, on a
possibly respaced step sequence). Both run under ``no_grad`` unless
``requires_grad=True``, which gives reparameterised, differentiable samples.
:func:`diffuse_forward` is the optional SDEdit-style jump ``delta -> k*``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from itertools import pairwise
from typing import Protocol

import torch
from torch import Tensor

from cadiff_torchrl._utils import check_int
from cadiff_torchrl.diffusion.schedule import NoiseSchedule

__all__ = [
    "ddim_sample",
    "ddpm_sample",
    "diffuse_forward",
    "guided_eps",
    "sampling_timesteps",
    "tweedie_denoise",
]


class ScoreNetwork(Protocol):
    """``net(x, k, guidance=None, drop=None) -> eps``, all ``(*batch, .)``; ``k`` may be a
    0-d tensor shared by all rows (see networks.py)."""

    def __call__(
        self, x: Tensor, k: Tensor, guidance: Tensor | None = None, drop: Tensor | None = None
    ) -> Tensor: ...


def sampling_timesteps(start_step: int, num_steps: int, end_step: int = 0) -> list[int]:
    """Evenly spaced, strictly decreasing steps ``[start_step, ..., end_step]``.

    Args:
        start_step: ``k*``, the step the chain starts from (>= 0).
        num_steps: number of network evaluations (>= 1); capped at ``start_step - end_step``.
        end_step: the last step (default 0); the network is evaluated only above it.

    Returns:
        List of ``min(num_steps, start_step - end_step) + 1`` ints (``[end_step]`` when
        ``start_step <= end_step``).
    """
    check_int("num_sampling_steps", num_steps)
    span = start_step - end_step
    if span <= 0:
        return [end_step]
    n = min(num_steps, span)
    return [end_step + round(span * (n - i) / n) for i in range(n + 1)]


def guided_eps(
    network: ScoreNetwork, x: Tensor, k: int, guidance: Tensor | None, guidance_weight: float
) -> Tensor:
    """Classifier-free guided noise ``(1 + w) eps(x, y, k) - w eps(x, null, k)`` (method.md §2).

    Args:
        network: noise predictor.
        x: input at step ``k``, shape ``(n, dim)``.
        k: scalar step.
        guidance: ``(n, g)`` or None (null token).
        guidance_weight: ``w``; 0 is purely conditional and costs one call.

    Returns:
        ``eps``, shape ``(n, dim)``.
    """
    n = x.shape[0]
    step = torch.full((), k, device=x.device)  # one step for all rows: embedded once
    if guidance is None or guidance_weight == 0.0:
        return network(x, step, guidance)
    # one batched call for the conditional and the unconditional branch
    drop = torch.cat([x.new_zeros(n, dtype=torch.bool), x.new_ones(n, dtype=torch.bool)])
    eps = network(torch.cat([x, x]), step, torch.cat([guidance, guidance]), drop)
    eps_c, eps_u = eps[:n], eps[n:]
    return (1.0 + guidance_weight) * eps_c - guidance_weight * eps_u


def diffuse_forward(
    schedule: NoiseSchedule,
    x_delta: Tensor,
    delta: int,
    start_step: int,
    *,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
) -> Tensor:
    """SDEdit-style jump: sample ``q(x^{k*} | x^delta)`` (identity when ``k* == delta``).

    Args:
        schedule: the noise schedule.
        x_delta: perturbed input read as ``x^delta``, shape ``(n, dim)``.
        delta: its step.
        start_step: ``k* >= delta``.
        generator: RNG for the noise when ``noise`` is None.
        noise: optional injected standard normal noise, shape ``(n, dim)``.

    Returns:
        ``x^{k*}``, shape ``(n, dim)``.
    """
    if start_step == delta:
        return x_delta
    if noise is None:
        noise = torch.randn(
            x_delta.shape, generator=generator, device=x_delta.device, dtype=x_delta.dtype
        )
    return schedule.add_noise_from(x_delta, delta, noise, start_step)


def ddim_sample(
    network: ScoreNetwork,
    schedule: NoiseSchedule,
    x_start: Tensor,
    guidance: Tensor | None,
    *,
    start_step: int,
    num_steps: int,
    guidance_weight: float = 0.0,
    requires_grad: bool = False,
    project_x0: Callable[[Tensor], Tensor] | None = None,
    end_step: int = 0,
) -> Tensor:
    """Deterministic DDIM chain ``k* -> 0`` (Song et al. 2021, eq. 12 with eta = 0).

    Args:
        network: noise predictor.
        schedule: the noise schedule.
        x_start: ``x^{k*}``, shape ``(n, dim)``.
        guidance: ``(n, g)`` or None.
        start_step: ``k*``.
        num_steps: network evaluations (capped at ``k*``).
        guidance_weight: classifier-free guidance weight ``w``.
        requires_grad: build an autograd graph through the chain.
        project_x0: maps each step's ``x^0`` estimate onto the data's support (diffusers'
            ``clip_sample`` generalised); ``eps`` is then recomputed from the projected
            ``x^0``. Near ``k = K`` the estimate divides by ``sqrt(abar_K)`` (0.006 at the
            paper's schedule), so without it a small ``eps`` error becomes a huge ``x^0``.
        end_step: evaluate the network only above this step and return the last ``x^0``
            estimate (for a network trained only above ``delta``); 0: the full chain.

    Returns:
        ``x^0``, shape ``(n, dim)``.
    """
    ts = sampling_timesteps(schedule.check_step(start_step, "start_step"), num_steps, end_step)
    abar = schedule.abar64
    x = x_start
    with torch.set_grad_enabled(requires_grad):
        for k, k_prev in pairwise(ts):
            eps = guided_eps(network, x, k, guidance, guidance_weight)
            x0 = (x - math.sqrt(1.0 - abar[k]) * eps) / math.sqrt(abar[k])  # eq. 9
            if project_x0 is not None:
                x0 = project_x0(x0)
                eps = (x - math.sqrt(abar[k]) * x0) / math.sqrt(1.0 - abar[k])
            if k_prev == end_step > 0:
                return x0
            x = math.sqrt(abar[k_prev]) * x0 + math.sqrt(1.0 - abar[k_prev]) * eps
    return x


def tweedie_denoise(
    network: ScoreNetwork,
    schedule: NoiseSchedule,
    x_delta: Tensor,
    guidance: Tensor | None,
    *,
    delta: int,
    score_step: int,
    guidance_weight: float = 0.0,
    requires_grad: bool = False,
    project_x0: Callable[[Tensor], Tensor] | None = None,
) -> Tensor:
    """One-call posterior mean of ``x^0`` given ``x^delta`` (Tweedie's formula).

    ``E[x^0 | x^delta] = (x^delta + (1 - abar_delta) grad log p_delta(x^delta)) /
    sqrt(abar_delta)``, with the score of the *perturbed* data's density read from the
    network at ``score_step >= delta`` (``score = -eps / sqrt(1 - abar_k)``). Term B of
    :class:`~cadiff_torchrl.objectives.adm.ADMLoss` trains exactly that score from the
    perturbed inputs themselves (no self-generated target), so this needs no model of the
    clean data below ``delta`` (Noise2Score, Kim & Ye 2021). ``score_step = delta + 1`` reads
    it one step above ``delta`` (term B's lowest step).

    Args:
        network: noise predictor.
        schedule: the noise schedule.
        x_delta: ``x^delta``, shape ``(n, dim)``.
        guidance: ``(n, g)`` or None.
        delta: the step ``x_delta`` is read as.
        score_step: where the score is read (``>= delta``).
        guidance_weight: classifier-free guidance weight ``w``.
        requires_grad: build an autograd graph.
        project_x0: maps the ``x^0`` estimate onto the data's support.

    Returns:
        ``x^0``, shape ``(n, dim)``.
    """
    k = schedule.check_step(score_step, "score_step")
    if k < delta:
        raise ValueError(f"score_step must be >= delta={delta}, got {score_step}.")
    abar = schedule.abar64
    with torch.set_grad_enabled(requires_grad):
        eps = guided_eps(network, x_delta, k, guidance, guidance_weight)
        scale = (1.0 - abar[delta]) / math.sqrt(1.0 - abar[k])
        x0 = (x_delta - scale * eps) / math.sqrt(abar[delta])
        return project_x0(x0) if project_x0 is not None else x0


def ddpm_sample(
    network: ScoreNetwork,
    schedule: NoiseSchedule,
    x_start: Tensor,
    guidance: Tensor | None,
    *,
    start_step: int,
    num_steps: int | None = None,
    guidance_weight: float = 0.0,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
    requires_grad: bool = False,
) -> Tensor:
    """Ancestral DDPM chain ``k* -> 0``: ``x^{k'} ~ q(x^{k'} | x^k, x_hat^0)`` at each step.

    With ``num_steps=None`` every step ``k* .. 1`` is taken (Ho et al. 2020, Alg. 2);
    otherwise the chain is respaced on :func:`sampling_timesteps` with the exact
    posterior between non-adjacent steps (Nichol & Dhariwal 2021, respacing).

    Args:
        network: noise predictor.
        schedule: the noise schedule.
        x_start: ``x^{k*}``, shape ``(n, dim)``.
        guidance: ``(n, g)`` or None.
        start_step: ``k*``.
        num_steps: network evaluations, None for all ``k*`` steps.
        guidance_weight: classifier-free guidance weight ``w``.
        generator: RNG for the ancestral noise when ``noise`` is None.
        noise: optional injected noise, shape ``(num_transitions, n, dim)``.
        requires_grad: build an autograd graph (noise is then an exogenous input).

    Returns:
        ``x^0``, shape ``(n, dim)``.
    """
    k_star = schedule.check_step(start_step, "start_step")
    ts = sampling_timesteps(k_star, k_star if num_steps is None else num_steps)
    if k_star == 0:
        return x_start
    n_trans = len(ts) - 1
    if noise is not None and noise.shape != (n_trans, *x_start.shape):
        raise ValueError(
            f"noise must have shape {(n_trans, *x_start.shape)}, got {tuple(noise.shape)}."
        )
    abar = schedule.abar64
    x = x_start
    with torch.set_grad_enabled(requires_grad):
        for i, (k, k_prev) in enumerate(pairwise(ts)):
            eps = guided_eps(network, x, k, guidance, guidance_weight)
            x0 = (x - math.sqrt(1.0 - abar[k]) * eps) / math.sqrt(abar[k])  # eq. 9
            ratio = abar[k] / abar[k_prev]  # alpha of the (respaced) transition
            beta = 1.0 - ratio
            # posterior q(x^{k'} | x^k, x^0), Ho et al. 2020 eqs. 6-7 with abar_{k-1} -> abar_{k'}
            c0 = math.sqrt(abar[k_prev]) * beta / (1.0 - abar[k])
            ck = math.sqrt(ratio) * (1.0 - abar[k_prev]) / (1.0 - abar[k])
            x = c0 * x0 + ck * x
            if k_prev > 0:
                var = beta * (1.0 - abar[k_prev]) / (1.0 - abar[k])
                z = noise[i] if noise is not None else _randn_like(x, generator)
                x = x + math.sqrt(var) * z
    return x


def _randn_like(x: Tensor, generator: torch.Generator | None) -> Tensor:
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
