"""``CaDiffLoss``: the CaDiff front-end and any TorchRL off-policy loss as one ``LossModule``.

An update has TorchRL's shape::

    loss_td = loss(batch)      # every loss_* entry and the diagnostics
    loss.backward(loss_td)     # each loss into the parameters its gradient-table row names
    optim.step()
    updater.step()             # the RL loss's target networks (SoftUpdate on loss.rl_loss)

``loss.backward`` is the one backward of the update: a plain ``sum().backward()`` would be
wrong, because the actor loss of SAC, TD3 and CrossQ evaluates the critic on the state entry
the critic loss reads, whose graph reaches the encoder (docs/method.md §4).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from cadiff_torchrl.frontend import CaDiffFrontEnd

__all__ = ["ACTOR_LOSSES", "CaDiffLoss", "backward", "rl_groups"]

#: TorchRL's actor losses (SAC, TD3, CrossQ) evaluate the critic on the state entry the
#: critic loss reads, which carries the graph to zeta: :func:`backward` stops them at the actor.
ACTOR_LOSSES = ("loss_actor",)


def rl_groups(loss: LossModule) -> dict[str, list[nn.Parameter]]:
    """A TorchRL loss's trainable parameters by gradient-table group (``actor``, ``qvalue``,
    and ``alpha`` where it tunes the entropy temperature: SAC, CrossQ)."""
    groups = {
        "actor": list(loss.actor_network_params.values(True, True)),
        "qvalue": list(loss.qvalue_network_params.values(True, True)),
    }
    if hasattr(loss, "log_alpha"):
        groups["alpha"] = [loss.log_alpha]
    return groups


def backward(
    losses: TensorDictBase,
    weights: dict[str, float],
    actor_params: list[nn.Parameter],
    *,
    retain_graph: bool = False,
) -> None:
    """Back-propagate the ``loss_*`` entries of ``losses`` named in ``weights``, each times
    its weight: an actor loss (:data:`ACTOR_LOSSES`) only into ``actor_params``
    (``torch.autograd.backward(inputs=...)``), every other loss in one ordinary backward.

    Without it, the actor loss of the RL loss behind :class:`CaDiffFrontEnd` would also
    train zeta (and theta's chain) through the critic's input.
    """
    rest: torch.Tensor | None = None
    for name, weight in weights.items():
        value = losses.get(name) * weight
        if name in ACTOR_LOSSES:
            torch.autograd.backward(value, inputs=actor_params, retain_graph=True)
        else:
            rest = value if rest is None else rest + value
    if rest is not None and rest.requires_grad:
        rest.backward(retain_graph=retain_graph)


class CaDiffLoss(LossModule):
    """The front-end (encoder, theta, phi and their ADM and bisimulation losses) in front of a
    TorchRL loss, unchanged, reading ``frontend.out_key``.

    Args:
        frontend: a :class:`~cadiff_torchrl.frontend.CaDiffFrontEnd`.
        rl_loss: ``SACLoss``, ``TD3Loss``, ``CrossQLoss``... whose actor and critic read
            ``frontend.out_key``.
        bisim_weight: multiplier of the ``loss_bisim*`` entries in the backward, > 0.

    Example:
        >>> loss = CaDiffLoss(frontend, SACLoss(actor, qvalue))
        >>> loss_td = loss(batch)
        >>> loss.backward(loss_td)
    """

    def __init__(
        self, frontend: CaDiffFrontEnd, rl_loss: LossModule, *, bisim_weight: float = 1.0
    ) -> None:
        super().__init__()
        if not isinstance(bisim_weight, int | float) or not 0 < bisim_weight < float("inf"):
            raise ValueError(f"bisim_weight must be a number > 0, got {bisim_weight!r}")
        self.rl_loss, self.frontend = rl_loss, frontend
        self.bisim_weight = float(bisim_weight)
        self._actor_params: list[nn.Parameter] | None = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, batch: TensorDictBase) -> TensorDict:
        """All ``loss_*`` entries of one update and detached diagnostics: the front-end's ADM
        and bisimulation terms, then the TorchRL loss's own output (alpha, entropy...)."""
        rl_batch, aux = self.frontend(batch)
        rl = self.rl_loss(rl_batch)
        # TD3Loss also returns per-sample values (pred_value, target_value...): their means
        metrics = {k: v if v.ndim == 0 else v.detach().mean() for k, v in rl.items()}
        return TensorDict({**aux.to_dict(), **metrics}, batch_size=[])

    def weights(self, names: Iterable[str]) -> dict[str, float]:
        """Each ``loss_*`` entry's weight in the backward (``bisim_weight`` on the
        bisimulation terms, 1 elsewhere)."""
        return {n: self.bisim_weight if n.startswith("loss_bisim") else 1.0 for n in names}

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Every trainable part by its gradient-table name: the RL loss's, then the
        front-end's."""
        return {**rl_groups(self.rl_loss), **self.frontend.module_groups()}

    def param_groups(self, lr: float) -> list[dict]:
        """An optimiser's parameter groups, one per group the gradient table names (each
        parameter once; a trainable group that no loss's row names is refused)."""
        trained = set().union(*self.frontend.table.values())
        seen: set[int] = set()
        groups = []
        for name, params in self.module_groups().items():
            unique = [p for p in params if id(p) not in seen and p.requires_grad]
            if unique and name not in trained:
                raise ValueError(f"module group {name!r}: no loss of the gradient table trains it")
            seen.update(id(p) for p in unique)
            if unique:
                groups.append({"params": unique, "lr": lr, "name": name})
        return groups

    def actor_parameters(self) -> list[nn.Parameter]:
        """The parameters the actor loss trains: the groups of its gradient-table row (the
        actor's, and the actor's own encoder when it has one)."""
        if self._actor_params is None:
            row = self.frontend.table["loss_actor"]
            groups = self.module_groups().items()
            params = [p for name, ps in groups if name in row for p in ps]
            self._actor_params = [p for p in params if p.requires_grad]
        return self._actor_params

    def backward(
        self,
        loss_td: TensorDictBase,
        *,
        weights: dict[str, float] | None = None,
        retain_graph: bool = False,
    ) -> None:
        """Back-propagate the ``loss_*`` entries named in ``weights``, each times its weight
        (default: every entry of ``loss_td``, weighted by :meth:`weights`; a delayed actor
        leaves its entries out); the actor loss only into the actor
        (:func:`backward`)."""
        if weights is None:
            weights = self.weights(n for n in loss_td.keys() if n.startswith("loss_"))  # noqa: SIM118
        backward(loss_td, weights, self.actor_parameters(), retain_graph=retain_graph)
