"""CaDiff bisimulation loss between causal state and observation (SPEC §3, §4; paper eq. (12)).

``L_BS(zeta) = C_s / 2 E[W2(P(s_hat_{t+1} | s_hat_t, a_t), theta(zeta(o_t), a_t))]`` and
``L_BR(zeta) = C_r / 2 E[W2(P(r_{t+1} | s_hat_t, a_t), phi(zeta(o_t), a_t))]``: their sum is half
the sampled-action estimate of the metric ``d(s_hat_t, o_t)`` of paper Definition 3. Each
distribution is summarised by a diagonal Gaussian over ``M`` denoiser samples (``M = 1``: point
masses, W2 = Euclidean distance).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl.bisim.wasserstein import diagonal_gaussian_w2, sample_mean_std
from cadiff_torchrl.checks import check_finite

__all__ = ["BisimulationLoss", "check_bisimulation_weights"]


@contextmanager
def frozen_parameters(module: nn.Module) -> Iterator[None]:
    """Context in which ``module``'s parameters do not require grad: gradients flow through
    its inputs but never reach its weights (e.g. theta on the critic or bisimulation path).

    The flags are restored on exit, even on error; parameters that did not require grad are
    left alone. (Toggling the flags costs ~1 µs per parameter; swapping in detached copies
    through ``TensorDict.to_module`` cost ~250 µs per call.)

    Example:
        >>> net = nn.Linear(2, 1)
        >>> x = torch.ones(1, 2, requires_grad=True)
        >>> with frozen_parameters(net):
        ...     net(x).sum().backward()
        >>> net.weight.grad is None and x.grad is not None and net.weight.requires_grad
        True
    """
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def _rows(t: Tensor) -> Tensor:
    """``(*batch, d) -> (N, d)``."""
    return t.reshape(-1, t.shape[-1])


def check_bisimulation_weights(c_r: float, c_s: float, gamma: float | None = None) -> None:
    """Validate ``C_r, C_s in (0, 1)``, ``C_r + C_s < 1`` and, with ``gamma``, ``C_s >= gamma``.

    The last condition is the one Theorem 1's value bound needs (SPEC §3).
    """
    for name, value in (("c_r", c_r), ("c_s", c_s)):
        if not isinstance(value, int | float) or not 0 < value < 1:
            raise ValueError(f"{name} must be a number in (0, 1), got {value!r}")
    if not c_r + c_s < 1:
        raise ValueError(f"c_r + c_s must be < 1, got {c_r} + {c_s} = {c_r + c_s}")
    if gamma is not None and not c_s >= gamma:
        raise ValueError(f"c_s must be >= gamma for the value bound, got c_s={c_s} < gamma={gamma}")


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


class BisimulationLoss(LossModule):
    """CaDiff bisimulation losses ``loss_bisim_state`` and ``loss_bisim_reward``.

    Gradients reach the encoder ``zeta`` only: targets are computed from detached ``s_hat_t``
    under ``no_grad``; predictions call the denoisers with detached parameters, so the
    reparameterised sample is differentiable w.r.t. ``zeta(o_t)`` but not w.r.t. theta / phi.

    Args:
        encoder: writes ``tensor_keys.encoded`` (default ``keys.STATE_NOISY``) from its in_keys.
        state_denoiser: theta; in_keys ``[x, guidance_state, guidance_action]``, one out_key.
        reward_denoiser: phi; same layout, ``x`` the reward ``(*batch, 1)``.
        c_r: reward weight in (0, 1).
        c_s: state weight in (0, 1), ``c_r + c_s < 1``.
        num_samples: ``M``, denoiser samples per distribution.
        gamma: if given, also require ``c_s >= gamma`` (Theorem 1's value bound).

    Input keys (``set_keys``): ``state`` (s_hat_t, ``(*batch, d)``), ``action`` (``(*batch,
    d_a)``), ``next_state_noisy`` (``("next", STATE_NOISY)``, s_tilde_{t+1}), ``next_reward``
    (``("next", REWARD)``, ``(*batch, 1)``) and the encoder's in_keys. If the batch already
    holds ``encoded`` with an autograd graph (zeta(o_t) computed for the critic), it is
    reused instead of running the encoder a second time; a stored encoding without a graph
    (e.g. written at acting time) is ignored and recomputed.

    The target means are returned too (``target_state``: ``theta(s_tilde_{t+1} | s_hat_t,
    a_t)``, ``target_reward``: ``phi(r_{t+1} | s_hat_t, a_t)``, detached, ``(*batch, d)``):
    the denoised next state and reward a critic needs, so a caller does not run the two
    denoisers again (with one deterministic DDIM sample they are exactly those values).

    Example:
        >>> from tensordict.nn import TensorDictModule as Mod
        >>> enc = Mod(torch.nn.Linear(3, 2), ["observation"], ["state_noisy"])
        >>> th = Mod(lambda x, s, a: x + s + a, [("next", "state_noisy"), "g_s", "g_a"], ["o"])
        >>> ph = Mod(lambda x, s, a: x + s[..., :1] + a, [("next", "reward"), "g_s", "g_a"], ["o"])
        >>> loss = BisimulationLoss(enc, th, ph, c_r=0.4, c_s=0.5)
        >>> td = TensorDict({"observation": torch.randn(8, 3), "state_denoised": torch.randn(8, 2),
        ...     "action": torch.randn(8, 1), ("next", "state_noisy"): torch.randn(8, 2),
        ...     ("next", "reward"): torch.randn(8, 1)}, [8])
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss"))
        ['loss_bisim_reward', 'loss_bisim_state']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            state: s_hat_t, the target's guidance state. Defaults to ``keys.STATE``.
            action: a_t. Defaults to ``keys.ACTION``.
            next_state_noisy: s_tilde_{t+1}, theta's perturbed input. Defaults to
                ``("next", keys.STATE_NOISY)``.
            next_reward: r_{t+1}, phi's perturbed input. Defaults to ``("next", keys.REWARD)``.
            encoded: the encoder's output zeta(o_t). Defaults to ``keys.STATE_NOISY``.
        """

        state: NestedKey = keys.STATE
        action: NestedKey = keys.ACTION
        next_state_noisy: NestedKey = (keys.NEXT, keys.STATE_NOISY)
        next_reward: NestedKey = (keys.NEXT, keys.REWARD)
        encoded: NestedKey = keys.STATE_NOISY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: TensorDictModuleBase,
        state_denoiser: TensorDictModuleBase,
        reward_denoiser: TensorDictModuleBase,
        *,
        c_r: float,
        c_s: float,
        num_samples: int = 1,
        gamma: float | None = None,
    ) -> None:
        super().__init__()
        check_bisimulation_weights(c_r, c_s, gamma)
        if not isinstance(num_samples, int) or isinstance(num_samples, bool) or num_samples < 1:
            raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}")
        for name, module in (
            ("encoder", encoder),
            ("state_denoiser", state_denoiser),
            ("reward_denoiser", reward_denoiser),
        ):
            if not isinstance(module, TensorDictModuleBase):
                raise TypeError(f"{name} must be a TensorDictModuleBase, got {type(module)}")
        for name, module in (
            ("state_denoiser", state_denoiser),
            ("reward_denoiser", reward_denoiser),
        ):
            if len(module.in_keys) != 3 or len(module.out_keys) != 1:
                raise ValueError(
                    f"{name} must have in_keys [x, guidance_state, guidance_action] and one "
                    "out_key, "
                    f"got in_keys={module.in_keys}, out_keys={module.out_keys}"
                )
        self.encoder = encoder
        self.state_denoiser = state_denoiser
        self.reward_denoiser = reward_denoiser
        self.c_r = float(c_r)
        self.c_s = float(c_s)
        self.num_samples = num_samples
        check_encoder_keys(self)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        check_encoder_keys(self)  # set_keys re-checks

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict."""
        k = self.tensor_keys
        return [k.state, k.action, k.next_state_noisy, k.next_reward, *self.encoder.in_keys]

    @property
    def out_keys(self) -> list[str]:
        """Keys of the returned tensordict."""
        return [
            "loss_bisim_state",
            "loss_bisim_reward",
            "w2_state",
            "w2_reward",
            "bisim_distance",
            "encoded_std",
            "target_state",
            "target_reward",
        ]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the losses. The input tensordict is not modified.

        Returns:
            TensorDict with ``loss_bisim_state``, ``loss_bisim_reward`` (scalars), detached
            diagnostics ``w2_state``, ``w2_reward`` (unweighted mean W2), ``bisim_distance``
            (mean ``C_r W_r + C_s W_s``), ``encoded_std`` (mean per-dim batch std of zeta), and
            the detached target means ``target_state`` / ``target_reward`` (``(*batch, d)``).
        """
        k = self.tensor_keys
        self._check_input(tensordict)
        encoded = tensordict.get(k.encoded, None)
        if encoded is None or not encoded.requires_grad:  # stored data has no graph to zeta
            td = tensordict.select(*self.encoder.in_keys).copy()
            encoded = self.encoder(td).get(k.encoded)
        state = tensordict.get(k.state).detach()
        action = tensordict.get(k.action).detach()
        w_state, target_state = self._distribution_distance(
            self.state_denoiser, tensordict.get(k.next_state_noisy), state, encoded, action
        )
        w_reward, target_reward = self._distribution_distance(
            self.reward_denoiser, tensordict.get(k.next_reward), state, encoded, action
        )
        # L_BS = C_s/2 E[W], L_BR = C_r/2 E[W] (paper eq. (12), weighted as in Definition 3).
        loss_state = 0.5 * self.c_s * w_state.mean()
        loss_reward = 0.5 * self.c_r * w_reward.mean()
        flat = encoded.detach().reshape(-1, encoded.shape[-1])
        return TensorDict(
            {
                "loss_bisim_state": loss_state,
                "loss_bisim_reward": loss_reward,
                "w2_state": w_state.detach().mean(),
                "w2_reward": w_reward.detach().mean(),
                "bisim_distance": (self.c_r * w_reward + self.c_s * w_state).detach().mean(),
                "encoded_std": flat.std(0).mean() if flat.shape[0] > 1 else flat.new_zeros(()),
                "target_state": target_state,
                "target_reward": target_reward,
            },
            batch_size=[],
        )

    def _distribution_distance(
        self,
        denoiser: TensorDictModuleBase,
        x: Tensor,
        target_state: Tensor,
        encoded: Tensor,
        action: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """W2 between the diagonal-Gaussian summaries of target and prediction, ``(*batch,)``,
        and the target mean ``(*batch, d_x)``.

        Target and prediction go through the denoiser in one call on the stacked batch
        (half the sampler's network calls); the target half has no path to ``zeta``
        (``s_hat_t`` is detached, the denoiser's parameters too) and is detached.
        """
        batch, d_x = x.shape[:-1], x.shape[-1]
        x, action = _rows(x.detach()), _rows(action)
        n = x.shape[0]
        both = self._sample(
            denoiser,
            torch.cat([x, x]),
            torch.cat([_rows(target_state.detach()), _rows(encoded)]),
            torch.cat([action, action]),
        )  # (M, 2n, d_x)
        target = both[:, :n].detach().reshape(-1, *batch, d_x)
        prediction = both[:, n:].reshape(-1, *batch, d_x)
        mean_t, std_t = sample_mean_std(target)
        mean_p, std_p = sample_mean_std(prediction)
        return diagonal_gaussian_w2(mean_t, std_t, mean_p, std_p), mean_t  # SPEC §3 closed form

    def _sample(
        self, denoiser: TensorDictModuleBase, x: Tensor, guide_state: Tensor, action: Tensor
    ) -> Tensor:
        """``M`` denoiser samples, ``(M, *batch, d_x)``, with the denoiser's parameters detached."""
        x_key, state_key, action_key = denoiser.in_keys
        batch = x.shape[:-1]
        td = TensorDict({x_key: x, state_key: guide_state, action_key: action}, batch_size=batch)
        td = td.expand(self.num_samples, *batch)
        with frozen_parameters(denoiser):
            out = denoiser(td)
        return out.get(denoiser.out_keys[0])

    def _check_input(self, tensordict: TensorDictBase) -> None:
        k = self.tensor_keys
        for key in (k.state, k.action, k.next_state_noisy, k.next_reward):
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"BisimulationLoss needs key {key!r} in the input tensordict")
            check_finite(f"input {key!r}", value)
        batch = tensordict.get(k.state).shape[:-1]
        for key in (k.action, k.next_state_noisy, k.next_reward):
            if tensordict.get(key).shape[:-1] != batch:
                raise ValueError(
                    f"{key!r} has batch shape {tuple(tensordict.get(key).shape[:-1])}, expected "
                    f"{tuple(batch)} like {k.state!r}"
                )
