"""DBC baseline: Deep Bisimulation for Control (Zhang et al. 2021), docs/method.md §3.

On pairs ``(i, j)`` of a permuted batch,
``L_bisim = (|z_i - z_j|_1 - |r_i - r_j| - gamma W2(P_hat(.|z_i, a_i), P_hat(.|z_j, a_j)))^2``,
with a Gaussian latent transition model ``P_hat`` trained by likelihood on the next latent and a
reward model trained on a reparameterised sample of the predicted next latent (as DBC does).

Gradients (tested parameter by parameter):

* ``loss_bisim`` -> encoder only (the W2 target comes from the transition model under
  ``no_grad`` on detached latents, as in DBC's ``update_encoder``);
* ``loss_transition`` -> transition model and encoder (through ``z_t``; the next latent target
  is computed under ``no_grad``);
* ``loss_reward`` -> reward model, transition model and encoder (DBC trains the encoder with
  the model losses).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite
from cadiff_torchrl.metrics.wasserstein import diagonal_gaussian_w2
from cadiff_torchrl.objectives.bisimulation import check_encoder_keys

__all__ = ["DBCBisimulationLoss", "GaussianTransitionModel"]


class GaussianTransitionModel(nn.Module):
    """``P_hat(z' | z, a) = N(mu, diag(sigma^2))``, DBC's probabilistic transition model.

    Args:
        latent_dim: size of ``z``.
        action_dim: size of ``a``.
        hidden_dim: width of the hidden layer.
        min_sigma: lower bound of ``sigma``.
        max_sigma: upper bound of ``sigma`` (``sigma = min + (max - min) sigmoid(.)``).

    Shapes: ``z`` ``(*batch, latent_dim)``, ``a`` ``(*batch, action_dim)``; returns ``(mu,
    sigma)``, each ``(*batch, latent_dim)``.

    Example:
        >>> mu, sigma = GaussianTransitionModel(latent_dim=3, action_dim=2)(
        ...     torch.zeros(4, 3), torch.zeros(4, 2))
        >>> mu.shape, bool((sigma > 0).all())
        (torch.Size([4, 3]), True)
    """

    def __init__(
        self,
        *,
        latent_dim: int,
        action_dim: int,
        hidden_dim: int = 200,
        min_sigma: float = 1e-4,
        max_sigma: float = 10.0,
    ) -> None:
        super().__init__()
        for name, value in (("latent_dim", latent_dim), ("action_dim", action_dim)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if not 0 < min_sigma < max_sigma:
            raise ValueError(f"need 0 < min_sigma < max_sigma, got {min_sigma}, {max_sigma}")
        self.trunk = nn.Sequential(
            nn.Linear(latent_dim + action_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU()
        )
        self.head = nn.Linear(hidden_dim, 2 * latent_dim)
        self.min_sigma, self.max_sigma = float(min_sigma), float(max_sigma)

    def forward(self, z: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        mu, raw = self.head(self.trunk(torch.cat([z, a], dim=-1))).chunk(2, dim=-1)
        sigma = self.min_sigma + (self.max_sigma - self.min_sigma) * torch.sigmoid(raw)
        return mu, sigma


class DBCBisimulationLoss(LossModule):
    """DBC losses ``loss_bisim``, ``loss_transition``, ``loss_reward`` (docs/method.md §3 baseline).

    Args:
        encoder: writes ``tensor_keys.encoded`` from its in_keys; run on the root (``o_t``) and,
            without grad, on ``"next"`` (``o_{t+1}``).
        transition_model: ``(z, a) -> (mu, sigma)``, e.g. :class:`GaussianTransitionModel`.
        reward_model: ``z' -> r``, ``(*batch, latent) -> (*batch, 1)``.
        gamma: discount in the bisimulation target, in ``[0, 1)``.
        generator: RNG for the pair permutation and the reparameterised sample (None: global).

    The batch is flattened to ``N`` pairs; the permutation is drawn with ``generator``. A
    batch holding ``encoded`` with an autograd graph and ``("next", encoded)`` (a caller that
    already ran the encoder, e.g. for the critic) is not encoded again; stored encodings
    without a graph are ignored and recomputed.

    Example:
        >>> from tensordict.nn import TensorDictModule as Mod
        >>> enc = Mod(torch.nn.Linear(4, 3), ["observation"], ["latent"])
        >>> loss = DBCBisimulationLoss(enc, GaussianTransitionModel(latent_dim=3, action_dim=1),
        ...     torch.nn.Linear(3, 1), gamma=0.99)
        >>> td = TensorDict({"observation": torch.randn(8, 4), "action": torch.randn(8, 1),
        ...     "next": {"observation": torch.randn(8, 4), "reward": torch.randn(8, 1)}}, [8])
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss"))
        ['loss_bisim', 'loss_reward', 'loss_transition']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: a_t. Defaults to ``keys.ACTION``.
            next_reward: r_{t+1}. Defaults to ``("next", keys.REWARD)``.
            encoded: the encoder's output. Defaults to ``keys.LATENT``.
        """

        action: NestedKey = keys.ACTION
        next_reward: NestedKey = (keys.NEXT, keys.REWARD)
        encoded: NestedKey = keys.LATENT

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: TensorDictModuleBase,
        transition_model: nn.Module,
        reward_model: nn.Module,
        *,
        gamma: float,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(encoder, TensorDictModuleBase):
            raise TypeError(f"encoder must be a TensorDictModuleBase, got {type(encoder)}")
        if not isinstance(gamma, int | float) or not 0 <= gamma < 1:
            raise ValueError(f"gamma must be a number in [0, 1), got {gamma!r}")
        self.encoder = encoder
        self.transition_model = transition_model
        self.reward_model = reward_model
        self.gamma = float(gamma)
        self.generator = generator
        check_encoder_keys(self)

    #: it guides nothing by a target encoder (the front-end's protocol; see CaDiffFrontEnd)
    needs_target_encoder = False

    def parameter_groups(self) -> dict[str, list[torch.nn.Parameter]]:
        """Its own models' parameters, by the gradient table's group names."""
        return {
            "dbc_transition": list(self.transition_model.parameters()),
            "dbc_reward": list(self.reward_model.parameters()),
        }

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        check_encoder_keys(self)  # set_keys re-checks

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict."""
        enc = list(self.encoder.in_keys)
        return [
            self.tensor_keys.action,
            self.tensor_keys.next_reward,
            *enc,
            *[_next(k) for k in enc],
        ]

    @property
    def out_keys(self) -> list[str]:
        """Keys of the returned tensordict."""
        return ["loss_bisim", "loss_transition", "loss_reward", "latent_distance", "bisim_target"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the three DBC losses; the input tensordict is not modified."""
        action, reward = self._read(tensordict)
        z, z_next = self._encodings(tensordict)
        z, z_next = z.reshape(action.shape[0], -1), z_next.reshape(action.shape[0], -1)
        perm = torch.randperm(z.shape[0], generator=self.generator, device=z.device)
        loss_bisim, z_dist, target = self._bisim_loss(z, action, reward, perm)
        mu, sigma = self.transition_model(z, action)
        # Gaussian NLL of the next latent (DBC's transition loss, constant dropped).
        loss_transition = (0.5 * ((z_next - mu) / sigma).pow(2) + sigma.log()).mean()
        eps = torch.randn(mu.shape, generator=self.generator, device=mu.device, dtype=mu.dtype)
        loss_reward = (self.reward_model(mu + sigma * eps) - reward).pow(2).mean()
        return TensorDict(
            {
                "loss_bisim": loss_bisim,
                "loss_transition": loss_transition,
                "loss_reward": loss_reward,
                "latent_distance": z_dist.detach().mean(),
                "bisim_target": target.mean(),
            },
            batch_size=[],
        )

    def _bisim_loss(
        self, z: Tensor, action: Tensor, reward: Tensor, perm: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(loss, |z_i - z_j|_1 (N,), target (N,))`` on the pairs ``(i, perm[i])``."""
        z_dist = (z - z[perm]).abs().sum(-1)
        with torch.no_grad():
            mu, sigma = self.transition_model(z.detach(), action)
            r_dist = (reward - reward[perm]).abs().sum(-1)
            w2 = diagonal_gaussian_w2(mu, sigma, mu[perm], sigma[perm])
            target = r_dist + self.gamma * w2  # docs/method.md §3 DBC target
        return (z_dist - target).pow(2).mean(), z_dist, target

    def _encodings(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """``(z_t, z_{t+1})``: reused when the batch holds a fresh ``encoded`` (with a graph)
        and ``("next", encoded)``, else computed (``z_{t+1}`` without grad)."""
        key = self.tensor_keys.encoded
        z = tensordict.get(key, None)
        z_next = tensordict.get(_next(key), None)
        if z is not None and z.requires_grad and z_next is not None:
            return z, z_next.detach()
        z = self._encode(tensordict)
        with torch.no_grad():
            z_next = self._encode(tensordict.get(keys.NEXT))
        return z, z_next

    def _encode(self, tensordict: TensorDictBase) -> Tensor:
        td = tensordict.select(*self.encoder.in_keys).copy()
        return self.encoder(td).get(self.tensor_keys.encoded)

    def _read(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        k = self.tensor_keys
        out = []
        for key in (k.action, k.next_reward):
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"DBCBisimulationLoss needs key {key!r} in the input tensordict")
            check_finite(f"input {key!r}", value)
            out.append(value.detach())
        action, reward = out
        if action.shape[:-1] != reward.shape[:-1] or reward.shape[-1] != 1:
            raise ValueError(
                f"action {tuple(action.shape)} and reward {tuple(reward.shape)} must be "
                "(*batch, d_a) and (*batch, 1) with the same batch"
            )
        return action.reshape(-1, action.shape[-1]), reward.reshape(-1, 1)


def _next(key: NestedKey) -> NestedKey:
    return (keys.NEXT, key) if isinstance(key, str) else (keys.NEXT, *key)
