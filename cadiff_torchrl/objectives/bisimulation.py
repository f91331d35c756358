"""CaDiff bisimulation losses (docs/method.md §3, §4; paper Definition 3, eq. (12), Theorem 1).

Two forms of loss on samples (``diffusion_bisimulation.DiffusionBisimulation`` draws theta's
and phi's conditional samples from an update's states and feeds them to either):

* ``BisimulationLoss`` (the paper's form, ``bisim.form=paper``): for each transition, W2
  between theta's (phi's) *conditional predictions* of the next latent (reward) guided by
  ``(s_hat_t, a_t)`` (the target) and by ``(zeta(o_t), a_t)`` (the prediction, whose graph
  reaches zeta through the guidance): ``L_BS = 1/2 E[W2]``, ``L_BR = 1/2 E[W2]`` (eq. 12's
  weights; Theorem 1's ``C_r``, ``C_s`` define the metric and the pairwise form).
* ``PairwiseBisimulationLoss`` (``bisim.form=pairwise``, Theorem 1's metric): on pairs
  ``(i, j)`` of the batch, regress ``|zeta_i - zeta_j|`` onto the detached target
  ``C_r |r_hat_i - r_hat_j| + C_s W2(P_i, P_j)``, whose fixed point is the bisimulation
  metric (DBC's construction with CaDiff's denoised reward and diffusion predictions).

Samples have shape ``(*batch, M, d)``; a distribution is summarised by the diagonal Gaussian
of its ``M`` samples (``|m1 - m2|^2 + |s1 - s2|^2``, docs/method.md §3).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite, check_number
from cadiff_torchrl.metrics.wasserstein import diagonal_gaussian_w2, safe_sqrt, sample_mean_std

__all__ = ["BisimulationLoss", "PairwiseBisimulationLoss", "check_bisimulation_weights"]


def check_bisimulation_weights(c_r: float, c_s: float, gamma: float | None = None) -> bool:
    """Validate ``C_r, C_s in (0, 1)``; warn unless Theorem 1's premise holds.

    Theorem 1 (``C_r |V(s_i) - V(s_j)| <= d(s_i, s_j)``) needs ``C_r + C_s < 1`` and, for the
    value bound under discount ``gamma``, ``C_s >= gamma``. Other weights still define a
    contraction (``C_s < 1``) and are allowed, with a ``UserWarning`` that names the theorem.

    Returns:
        Whether the premise holds.
    """
    for name, value in (("c_r", c_r), ("c_s", c_s)):
        check_number(name, value, gt=0, lt=1)
    problems = []
    if not c_r + c_s < 1:
        problems.append(f"c_r + c_s = {c_r + c_s:g} >= 1")
    if gamma is not None and not c_s >= gamma:
        problems.append(f"c_s = {c_s:g} < gamma = {gamma:g}")
    if problems:
        warnings.warn(
            "bisimulation weights do not satisfy Theorem 1's premise (c_r + c_s < 1 and "
            f"c_s >= gamma): {'; '.join(problems)}; the learned metric carries no value bound",
            UserWarning,
            stacklevel=2,
        )
    return not problems


def check_encoder_keys(loss: LossModule) -> None:
    """A bisimulation loss's encoder writes ``tensor_keys.encoded``; no in_key is a clean key."""
    encoded = loss.tensor_keys.encoded
    if encoded not in loss.encoder.out_keys:
        raise ValueError(
            f"encoder out_keys {loss.encoder.out_keys} must contain the encoded key "
            f"{encoded!r} (set_keys(encoded=...))"
        )
    bad = [k for k in loss.in_keys if keys.is_clean_key(k)]
    if bad:
        raise ValueError(f"{type(loss).__name__} may not read clean keys, got {bad}")


def _summary(samples: Tensor) -> tuple[Tensor, Tensor]:
    """Diagonal-Gaussian ``(mean, std)`` of ``(*batch, M, d)`` samples, each ``(*batch, d)``."""
    return sample_mean_std(samples.movedim(-2, 0))


def samples_w2(first: Tensor, second: Tensor) -> Tensor:
    """W2 between the diagonal-Gaussian summaries of two sample sets ``(*batch, M, d)``."""
    return diagonal_gaussian_w2(*_summary(first), *_summary(second))


def _check_samples(name: NestedKey, value: Tensor | None, batch: torch.Size) -> Tensor:
    if value is None:
        raise KeyError(f"the input tensordict needs {name!r}")
    if value.dim() < 2 or value.shape[:-2] != batch:
        raise ValueError(
            f"{name!r} must have shape (*batch, M, d) with batch {tuple(batch)}, "
            f"got {tuple(value.shape)}"
        )
    check_finite(f"input {name!r}", value)
    return value


class BisimulationLoss(LossModule):
    """The paper's CaDiff bisimulation losses ``loss_bisim_state`` and ``loss_bisim_reward``.

    ``L_BS = state_weight E[W2(P(s_{t+1} | s_hat_t, a_t), P(s_{t+1} | zeta(o_t), a_t))]`` and
    the same for the reward with ``reward_weight``; both weights are 1/2 by default, as the
    paper prints its two losses (eq. 12). Definition 3's ``C_r`` and ``C_s`` are not these
    weights: with ``C_r = 0.005`` they would switch ``L_BR`` off; they belong to
    :class:`PairwiseBisimulationLoss`. Targets are detached; the predictions carry the
    caller's graph (to zeta, through the guidance).

    Args:
        state_weight: weight of ``E[W2]`` in ``loss_bisim_state``, > 0.
        reward_weight: weight of ``E[W2]`` in ``loss_bisim_reward``, > 0.
        reward: compute ``loss_bisim_reward`` (False: only the state term).

    Input keys (``set_keys``), each ``(*batch, M, d)``: ``target_state`` /
    ``predicted_state`` (theta's samples of the next latent), ``target_reward`` /
    ``predicted_reward`` (phi's samples of the reward, ``d = 1``).

    Example:
        >>> loss = BisimulationLoss()
        >>> td = TensorDict({"target_state": torch.randn(8, 2, 4),
        ...     "predicted_state": torch.randn(8, 2, 4, requires_grad=True),
        ...     "target_reward": torch.randn(8, 2, 1),
        ...     "predicted_reward": torch.randn(8, 2, 1)}, [8])
        >>> loss(td)["loss_bisim_state"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            target_state: samples given ``(s_hat_t, a_t)``. Defaults to ``"target_state"``.
            predicted_state: samples given ``(zeta(o_t), a_t)``. Defaults to
                ``"predicted_state"``.
            target_reward: reward samples given ``(s_hat_t, a_t)``. Defaults to
                ``"target_reward"``.
            predicted_reward: reward samples given ``(zeta(o_t), a_t)``. Defaults to
                ``"predicted_reward"``.
        """

        target_state: NestedKey = "target_state"
        predicted_state: NestedKey = "predicted_state"
        target_reward: NestedKey = "target_reward"
        predicted_reward: NestedKey = "predicted_reward"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self, *, state_weight: float = 0.5, reward_weight: float = 0.5, reward: bool = True
    ) -> None:
        super().__init__()
        self.state_weight = check_number("state_weight", state_weight, gt=0)
        self.reward_weight = check_number("reward_weight", reward_weight, gt=0)
        self.reward = bool(reward)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        state = [k.target_state, k.predicted_state]
        return [*state, k.target_reward, k.predicted_reward] if self.reward else state

    @property
    def out_keys(self) -> list[str]:
        out = ["loss_bisim_state", "w2_state"]
        return [*out, "loss_bisim_reward", "w2_reward"] if self.reward else out

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Losses (scalars) and detached mean W2 per term; the input is not modified."""
        k = self.tensor_keys
        batch = tensordict.batch_size
        out: dict[str, Tensor] = {}
        terms = [("state", k.target_state, k.predicted_state, self.state_weight)]
        if self.reward:
            terms.append(("reward", k.target_reward, k.predicted_reward, self.reward_weight))
        for name, target_key, pred_key, weight in terms:
            target = _check_samples(target_key, tensordict.get(target_key, None), batch)
            pred = _check_samples(pred_key, tensordict.get(pred_key, None), batch)
            if target.shape != pred.shape:
                raise ValueError(
                    f"{target_key!r} {tuple(target.shape)} and {pred_key!r} "
                    f"{tuple(pred.shape)} must have the same shape"
                )
            w2 = samples_w2(target.detach(), pred)
            out[f"loss_bisim_{name}"] = weight * w2.mean()  # paper eq. (12): 1/2 E[W]
            out[f"w2_{name}"] = w2.detach().mean()
        return TensorDict(out, batch_size=[])


class PairwiseBisimulationLoss(LossModule):
    """Theorem 1's metric learned on pairs of the batch: ``loss_bisim_pairwise``.

    For pairs ``(i, pi(i))`` from a random permutation ``pi`` of the flattened batch,

        loss = E[(rho(zeta_i, zeta_j) - (C_r |r_i - r_j| + C_s W2(P_i, P_j)))^2],

    with ``rho(x, y) = |x - y|_2 / sqrt(d)`` (the RMS distance: the latent is layer-normalised
    to RMS 1 per dim) and W2 in the same units. The target is detached, and the next-state
    predictions ``P_i`` should come from a slowly moving *target* encoder's guidance. At the
    fixed point ``rho`` is the bisimulation metric of the policy's transitions (``P_i`` the
    predicted next latent given ``(s_i, a_i)``, sampled action: the pi-metric); a constant
    encoder is no solution where rewards differ.

    Args:
        c_r: reward weight in (0, 1).
        c_s: state weight in (0, 1).
        gamma: warn unless ``c_s >= gamma`` and ``c_r + c_s < 1`` (Theorem 1).
        generator: RNG of the pairing permutation (None: the global RNG).

    Input keys (``set_keys``): ``encoded`` (``(*batch, d)``, zeta(o_t) with its graph),
    ``reward`` (``(*batch, 1)``, the denoised reward), ``next_state`` (``(*batch, M, d)``,
    samples of the predicted next latent, detached).

    Example:
        >>> loss = PairwiseBisimulationLoss(c_r=0.005, c_s=0.99)
        >>> td = TensorDict({"latent": torch.randn(8, 4, requires_grad=True),
        ...     "reward_denoised": torch.randn(8, 1), "next_state": torch.randn(8, 2, 4)}, [8])
        >>> loss(td)["loss_bisim_pairwise"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            encoded: zeta(o_t). Defaults to ``keys.LATENT``.
            reward: denoised reward r_hat_{t+1}. Defaults to ``keys.REWARD_DENOISED``.
            next_state: predicted next-latent samples. Defaults to ``"next_state"``.
        """

        encoded: NestedKey = keys.LATENT
        reward: NestedKey = keys.REWARD_DENOISED
        next_state: NestedKey = "next_state"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        c_r: float,
        c_s: float,
        gamma: float | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        check_bisimulation_weights(c_r, c_s, gamma)
        self.c_r, self.c_s = float(c_r), float(c_s)
        self.generator = generator

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.encoded, k.reward, k.next_state]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_bisim_pairwise", "bisim_distance", "latent_distance"]

    def metric_target(self, reward: Tensor, next_state: Tensor, perm: Tensor) -> Tensor:
        """``C_r |r_i - r_pi(i)| + C_s W2(P_i, P_pi(i))`` for flat ``(N, 1)``, ``(N, M, d)``."""
        scale = 1.0 / math.sqrt(next_state.shape[-1])
        w2 = samples_w2(next_state, next_state[perm]) * scale
        return self.c_r * (reward - reward[perm]).abs().squeeze(-1) + self.c_s * w2

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The regression loss and detached means of the target and the latent distance."""
        k = self.tensor_keys
        batch = tensordict.batch_size
        encoded, reward = tensordict.get(k.encoded, None), tensordict.get(k.reward, None)
        for key, value, width in ((k.encoded, encoded, None), (k.reward, reward, 1)):
            if value is None:
                raise KeyError(f"the input tensordict needs {key!r}")
            if value.shape[:-1] != batch or (width is not None and value.shape[-1] != width):
                raise ValueError(f"{key!r} has shape {tuple(value.shape)}, batch {tuple(batch)}")
            check_finite(f"input {key!r}", value)
        assert encoded is not None and reward is not None
        samples = _check_samples(k.next_state, tensordict.get(k.next_state, None), batch)
        d = encoded.shape[-1]
        z, r = encoded.reshape(-1, d), reward.reshape(-1, 1).detach()
        nxt = samples.reshape(-1, *samples.shape[-2:]).detach()
        perm = torch.randperm(z.shape[0], generator=self.generator, device=z.device)
        with torch.no_grad():
            target = self.metric_target(r, nxt, perm)
        distance = safe_sqrt((z - z[perm]).pow(2).sum(-1)) / math.sqrt(d)
        return TensorDict(
            {
                "loss_bisim_pairwise": (distance - target).pow(2).mean(),
                "bisim_distance": target.mean(),
                "latent_distance": distance.detach().mean(),
            },
            batch_size=[],
        )
