"""Theta's and phi's conditional samples for the bisimulation losses (docs/method.md §3).

:func:`conditional_samples` draws ``M`` samples of a denoiser's conditional model;
:class:`DiffusionBisimulation` draws them from an update's causal states and feeds them to
:class:`~cadiff_torchrl.objectives.bisimulation.BisimulationLoss` (the paper's form) or
:class:`~cadiff_torchrl.objectives.bisimulation.PairwiseBisimulationLoss`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int, frozen_parameters
from cadiff_torchrl.metrics.nearest_neighbour import nearest_neighbour_ratio
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.objectives.bisimulation import BisimulationLoss, PairwiseBisimulationLoss

__all__ = ["DiffusionBisimulation", "conditional_samples", "sample_diagnostics"]


def conditional_samples(
    denoiser: AsyncDiffusionDenoiser,
    state: Tensor,
    action: Tensor,
    noise: Tensor,
    *,
    num_steps: int,
    project: Callable[[Tensor], Tensor] | None = None,
    end_step: int = 0,
) -> Tensor:
    """``M`` samples of the denoiser's conditional model given ``(state, action)``.

    The reverse process from ``x^K = noise`` (:meth:`AsyncDiffusionDenoiser.generate`) with
    the denoiser's parameters frozen: the samples are differentiable w.r.t. ``state`` when it
    requires grad (the bisimulation prediction), never w.r.t. the denoiser's weights.

    Args:
        denoiser: theta or phi, guidance = ``[state, action]``.
        state: guidance state ``(*batch, d_s)``.
        action: ``(*batch, d_a)``.
        noise: standard normal ``(*batch, M, x_dim)``; share it between the two
            distributions a loss compares (common random numbers).
        num_steps: DDIM steps from ``K``.
        project: ``x^0`` projection for this call (default: the denoiser's own).
        end_step: evaluate the network only above this step (``delta`` for a network that
            ``ADMLoss(term_a_weight=0)`` trains only above ``delta``); 0: the full chain.

    Returns:
        ``(*batch, M, x_dim)``.
    """
    m = noise.shape[-2]
    guidance = torch.cat([state, action.to(state.dtype)], dim=-1).unsqueeze(-2)
    shared = (
        getattr(denoiser.network, "broadcasts_guidance", False) and not denoiser.guidance_weight
    )
    if not shared:  # a network that needs one guidance row per sample
        guidance = guidance.expand(*guidance.shape[:-2], m, guidance.shape[-1])
    with frozen_parameters(denoiser.network):
        return denoiser.generate(
            guidance,
            noise,
            num_steps=num_steps,
            requires_grad=state.requires_grad,
            project=project,
            end_step=end_step,
        )


class DiffusionBisimulation(LossModule):
    """theta's (and phi's) conditional samples, drawn from an update's causal states, fed to
    a bisimulation loss of samples (docs/method.md §3).

    The paper's form (:class:`BisimulationLoss`): the target is guided by ``(s_hat_t, a_t)``
    (no graph), the prediction by ``(zeta(o_t), a_t)`` (its graph to zeta), from the same
    noise (common random numbers); phi's reward samples are clipped to the batch's observed
    reward range. The pairwise form (:class:`PairwiseBisimulationLoss`): the next-latent
    samples are guided by a target encoder's ``zeta_bar(o_t)`` (:attr:`needs_target_encoder`).
    The denoisers' weights are frozen in every sample (they train on their ADM objectives).

    Args:
        loss: :class:`BisimulationLoss` or :class:`PairwiseBisimulationLoss`.
        theta: the state denoiser (samples of the next latent).
        phi: the reward denoiser (the paper form's reward term), or None.
        num_samples: ``M`` samples per distribution.
        generation_steps: DDIM steps of a sample, from ``x^K``.
        end_at_delta: stop each chain at the denoiser's ``delta`` (for networks that
            ``ADMLoss(term_a_weight=0)`` trains only above it); False: the full chain.

    Input keys: ``keys.LATENT`` (``zeta(o_t)``), ``keys.STATE_DENOISED`` (``s_hat_t``),
    ``keys.ACTION``, ``("next", keys.LATENT)`` (the observed next latent, for the sample
    diagnostics), ``("next", keys.REWARD)`` (the observed reward), ``keys.REWARD_DENOISED``
    and, for the pairwise form, ``keys.LATENT_TARGET``. Output: the loss's entries and
    ``sample_nn_ratio`` / ``sample_spread_ratio`` (do the samples lie on the latents?).
    """

    def __init__(
        self,
        loss: BisimulationLoss | PairwiseBisimulationLoss,
        theta: AsyncDiffusionDenoiser,
        phi: AsyncDiffusionDenoiser | None = None,
        *,
        num_samples: int = 2,
        generation_steps: int = 2,
        end_at_delta: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(loss, BisimulationLoss | PairwiseBisimulationLoss):
            raise TypeError(
                f"loss must be a BisimulationLoss or a PairwiseBisimulationLoss, got {loss!r}"
            )
        if not isinstance(theta, AsyncDiffusionDenoiser):
            raise TypeError(f"theta must be an AsyncDiffusionDenoiser, got {theta!r}")
        check_int("num_samples", num_samples)
        check_int("generation_steps", generation_steps)
        self.loss, self.theta, self.phi = loss, theta, phi
        self.num_samples, self.generation_steps = num_samples, generation_steps
        self.end_at_delta = bool(end_at_delta)

    @property
    def needs_target_encoder(self) -> bool:
        """The pairwise form guides its samples by a target encoder's latent (the front-end
        keeps one)."""
        return isinstance(self.loss, PairwiseBisimulationLoss)

    @property
    def in_keys(self) -> list[NestedKey]:
        read: list[NestedKey] = [keys.LATENT, keys.ACTION, (keys.NEXT, keys.LATENT)]
        if self.needs_target_encoder:
            return [*read, keys.LATENT_TARGET, keys.REWARD_DENOISED]
        return [*read, keys.STATE_DENOISED, (keys.NEXT, keys.REWARD)]

    @property
    def out_keys(self) -> list[str]:
        return [*self.loss.out_keys, "sample_nn_ratio", "sample_spread_ratio"]

    def parameter_groups(self) -> dict[str, list[torch.nn.Parameter]]:
        """Parameters of its own: none (theta's and phi's belong to their ADM objectives)."""
        return {}

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _end(self, denoiser: AsyncDiffusionDenoiser) -> int:
        return denoiser.delta if self.end_at_delta else 0

    def _noise(self, like: Tensor, width: int) -> Tensor:
        shape = (*like.shape[:-1], self.num_samples, width)
        return torch.randn(*shape, device=like.device, dtype=like.dtype)

    def _samples(self, denoiser, state, action, noise, project=None) -> Tensor:
        return conditional_samples(
            denoiser,
            state,
            action,
            noise,
            num_steps=self.generation_steps,
            project=project,
            end_step=self._end(denoiser),
        )

    def _target_and_prediction(self, denoiser, s_hat, zeta, action, noise, project=None):
        with torch.no_grad():
            target = self._samples(denoiser, s_hat.detach(), action, noise, project)
        return target, self._samples(denoiser, zeta, action, noise, project)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        zeta, action = tensordict.get(keys.LATENT), tensordict.get(keys.ACTION)
        s_next = tensordict.get((keys.NEXT, keys.LATENT))
        noise = self._noise(zeta, zeta.shape[-1])
        batch = tensordict.batch_size
        if self.needs_target_encoder:
            with torch.no_grad():
                samples = self._samples(
                    self.theta, tensordict.get(keys.LATENT_TARGET), action, noise
                )
            inputs = {
                keys.LATENT: zeta,
                keys.REWARD_DENOISED: tensordict.get(keys.REWARD_DENOISED),
                "next_state": samples,
            }
        else:  # the paper's form
            s_hat = tensordict.get(keys.STATE_DENOISED)
            inputs = {}
            inputs["target_state"], inputs["predicted_state"] = self._target_and_prediction(
                self.theta, s_hat, zeta, action, noise
            )
            samples = inputs["target_state"]
            if self.phi is not None:
                reward = tensordict.get((keys.NEXT, keys.REWARD))
                clip = functools.partial(torch.clamp, min=reward.min(), max=reward.max())
                inputs["target_reward"], inputs["predicted_reward"] = self._target_and_prediction(
                    self.phi, s_hat, zeta, action, self._noise(zeta, 1), project=clip
                )
        out = self.loss(TensorDict(inputs, batch_size=batch)).to_dict()
        return TensorDict({**out, **sample_diagnostics(samples, s_next)}, batch_size=[])


def sample_diagnostics(samples: Tensor, latents: Tensor) -> dict[str, Tensor]:
    """Do conditional samples ``(N, M, d)`` lie on the data? ``sample_nn_ratio``
    (:func:`~cadiff_torchrl.metrics.nearest_neighbour.nearest_neighbour_ratio` against the
    observed next latents ``(N, d)``) and the per-dim batch spread as a ratio to theirs."""
    s = samples.detach()[..., 0, :].reshape(-1, samples.shape[-1])
    z = latents.detach().reshape(-1, latents.shape[-1])
    spread = s.std(0).mean() / z.std(0).mean().clamp_min(1e-8)
    return {"sample_nn_ratio": nearest_neighbour_ratio(s, z), "sample_spread_ratio": spread}
