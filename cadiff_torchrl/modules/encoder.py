"""The encoder ``zeta``: the interface every encoder gives the front-end (:class:`Encoder`),
and the window encoder, a GRU over a fixed history window (docs/method.md §3; the default,
carried encoder is :mod:`cadiff_torchrl.modules.recurrent_encoder`).

The window encoder maps the window of the last ``H`` (observation, previous action) rows (built by
:class:`~cadiff_torchrl.envs.history.HistoryWindow`) to the noised causal state
``s_tilde_t`` (paper §IV: "an RNN zeta(o_t) approximates P(s_tilde_t | o_t)"). The output
head is layer-normalised without affine parameters, so ``s_tilde`` has per-sample mean 0
and RMS 1: the normalised units the ADM expects (docs/method.md §2).

Design choice (window + transforms rather than a collector-carried ``GRUModule`` state)
and its measured cost and effect: ``docs/encoder.md``.
"""

from __future__ import annotations

from typing import Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs.transforms import Transform

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite, check_int
from cadiff_torchrl.envs.history import (
    DEFAULT_HISTORY,
    HistoryWindow,
    history_from_trajectory,
    history_row_dim,
)
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator

__all__ = [
    "Encoder",
    "WindowEncoder",
    "WindowGRUEncoder",
    "make_encoder",
]


def episode_start(observation: Tensor) -> Tensor:
    """The ``is_init`` flags ``[T]`` of one episode's rows from its reset: only row 0."""
    is_init = torch.zeros(observation.shape[0], dtype=torch.bool, device=observation.device)
    is_init[0] = True
    return is_init


class Encoder(Protocol):
    """What the front-end asks of ``zeta``, whichever history it reads (a stored window:
    :class:`WindowEncoder`; a state carried by the env:
    :class:`~cadiff_torchrl.modules.recurrent_encoder.RecurrentEncoder`).

    Besides a ``TensorDictModule``'s acting call (writes ``keys.LATENT``):

    * ``env_transforms()``: fresh env transforms acting needs (appended after the
      perturbation and the normalisation);
    * ``replay(batch, with_next)``: ``(transitions, s_tilde_t, s_tilde_{t+1})`` of a replay
      batch, ``s_tilde_t`` with its graph, ``s_tilde_{t+1}`` without (None unless
      ``with_next``);
    * ``estimate_noise(batch, estimator)``: fold zeta's response to one draw of the
      observation noise into a :class:`LatentNoiseEstimator`, return its estimate;
    * ``episode_latents(observation, action)``: the acting latents of one episode ``[T]``
      (from its reset) recomputed from its rows, e.g. on its clean observations;
    * ``replay_latents(observation, action)``: the latents an update computes for that
      episode's rows, or None where they are the acting latents by construction.
    """

    in_keys: list
    out_keys: list
    module: nn.Module

    def env_transforms(self) -> list[Transform]: ...

    def replay(
        self, batch: TensorDictBase, with_next: bool = True
    ) -> tuple[TensorDictBase, Tensor, Tensor | None]: ...

    def estimate_noise(self, batch: TensorDictBase, estimator: LatentNoiseEstimator) -> float: ...

    def episode_latents(self, observation: Tensor, action: Tensor) -> Tensor: ...

    def replay_latents(self, observation: Tensor, action: Tensor) -> Tensor | None: ...

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase: ...

    def parameters(self): ...


def check_encoder_sizes(**sizes: int) -> None:
    """Every size an int >= 1, ``latent_dim`` >= 2 (the layer-normalised head)."""
    for name, value in sizes.items():
        check_int(name, value)
    if sizes["latent_dim"] < 2:
        raise ValueError(
            f"latent_dim must be >= 2 for a layer-normalised head, got {sizes['latent_dim']}"
        )


class WindowGRUEncoder(nn.Module):
    """GRU over a left-padded window; padded rows are skipped exactly.

    The valid rows of a window form a contiguous suffix. They are rotated to the front
    and the GRU output is read at the last valid row; since a GRU is causal, the trailing
    padding never influences it. Hence the output on a window with ``n < H`` valid rows
    equals a GRU run from the episode start with a zero hidden state (what a
    collector-carried ``GRUModule`` with ``is_init`` computes).

    Args:
        obs_dim: observation width.
        action_dim: action width.
        hidden: GRU hidden size.
        latent_dim: width of ``s_tilde``.
        num_layers: GRU layers.

    Example:
        >>> net = WindowGRUEncoder(obs_dim=2, action_dim=1, hidden=32, latent_dim=8)
        >>> net(torch.zeros(5, 4, 4)).shape  # (*batch, H, obs_dim + action_dim + 1)
        torch.Size([5, 8])
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        action_dim: int,
        hidden: int = 64,
        latent_dim: int = 16,
        num_layers: int = 1,
    ) -> None:
        super().__init__()
        check_encoder_sizes(
            obs_dim=obs_dim,
            action_dim=action_dim,
            hidden=hidden,
            latent_dim=latent_dim,
            num_layers=num_layers,
        )
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.row_dim = history_row_dim(obs_dim, action_dim)
        self.hidden = hidden
        self.gru = nn.GRU(self.row_dim, hidden, num_layers=num_layers, batch_first=True)
        self.head = nn.Linear(hidden, latent_dim)
        # Fixed units for the ADM (docs/method.md §2): no learnable scale to drift.
        self.norm = nn.LayerNorm(latent_dim, elementwise_affine=False)

    def _check(self, window: torch.Tensor) -> None:
        if window.ndim < 2 or window.shape[-1] != self.row_dim:
            raise ValueError(
                f"window must have shape (*batch, H, {self.row_dim}), got {tuple(window.shape)}"
            )
        check_finite("window", window)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        """Encode windows.

        Args:
            window: ``(*batch, H, obs_dim + action_dim + 1)``, last channel = valid flag.

        Returns:
            ``(*batch, latent_dim)``: ``s_tilde``.
        """
        self._check(window)
        batch, (h, f) = window.shape[:-2], window.shape[-2:]
        flat = window.reshape(-1, h, f)
        valid = flat[..., -1] > 0.5  # (N, H)
        n_valid = valid.sum(-1)  # (N,)
        steps = torch.arange(h, device=window.device)
        n_pad = h - n_valid
        suffix = steps >= n_pad.unsqueeze(-1)
        if not torch.compiler.is_compiling() and not torch.equal(valid, suffix):
            raise ValueError("window's valid rows must be a contiguous suffix (left padding)")
        # Rotate valid rows to the front: row i of `rolled` is row (i + n_pad) % H.
        index = (steps + n_pad.unsqueeze(-1)) % h
        rolled = flat.gather(1, index.unsqueeze(-1).expand(-1, -1, f))
        out, _ = self.gru(rolled)  # (N, H, hidden)
        last = (n_valid - 1).clamp(min=0).view(-1, 1, 1).expand(-1, 1, self.hidden)
        features = out.gather(1, last).squeeze(1)
        # An all-padding window (e.g. a spec's zero()) encodes as the zero hidden state.
        features = features * (n_valid > 0).unsqueeze(-1).to(features.dtype)
        z = self.norm(self.head(features))
        return z.reshape(*batch, z.shape[-1])


class WindowEncoder(TensorDictModule):
    """``zeta`` reading the stored window of the last ``history`` steps
    (:class:`~cadiff_torchrl.envs.history.HistoryWindow`): the :class:`Encoder` interface
    over a :class:`WindowGRUEncoder`. A replay batch is i.i.d. transitions, each with its
    window at ``t`` and at ``t + 1`` (``("next", in_key)``)."""

    module: WindowGRUEncoder

    def __init__(
        self, net: WindowGRUEncoder, *, history: int, in_key: NestedKey, out_key: NestedKey
    ) -> None:
        check_int("history", history)
        super().__init__(net, in_keys=[in_key], out_keys=[out_key])
        self.history = history

    def env_transforms(self) -> list[Transform]:
        """A :class:`HistoryWindow` writing this encoder's window."""
        return [HistoryWindow(history=self.history, out_key=self.in_keys[0])]

    def replay(
        self, batch: TensorDictBase, with_next: bool = True
    ) -> tuple[TensorDictBase, Tensor, Tensor | None]:
        """zeta on each transition's stored windows (the batch is the transitions)."""
        window = self.in_keys[0]
        s_t = self.module(batch.get(window))
        if not with_next:
            return batch, s_t, None
        with torch.no_grad():
            s_next = self.module(batch.get((keys.NEXT, window)))
        return batch, s_t, s_next

    def estimate_noise(self, batch: TensorDictBase, estimator: LatentNoiseEstimator) -> float:
        """Re-perturb the stored windows (:meth:`LatentNoiseEstimator.update`)."""
        window = batch.get(self.in_keys[0])
        return estimator.update(self.module, window, obs_dim=self.module.obs_dim)

    def episode_latents(self, observation: Tensor, action: Tensor) -> Tensor:
        """zeta on the windows of one episode's rows (:func:`history_from_trajectory`)."""
        is_init = episode_start(observation)
        windows = history_from_trajectory(observation, action, is_init, history=self.history)
        return self.module(windows)

    def replay_latents(self, observation: Tensor, action: Tensor) -> None:
        """None: an update reads the stored windows, i.e. the acting latents exactly."""
        return None


def make_encoder(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: int = 64,
    latent_dim: int = 16,
    num_layers: int = 1,
    history: int = DEFAULT_HISTORY,
    in_key: NestedKey = keys.HISTORY,
    out_key: NestedKey = keys.LATENT,
) -> WindowEncoder:
    """Build ``zeta`` over a stored window: reads the window, writes ``s_tilde``.

    Args:
        obs_dim: observation width (after masking).
        action_dim: action width.
        hidden: GRU hidden size.
        latent_dim: width of ``s_tilde``.
        num_layers: GRU layers.
        history: window length ``H`` of the :class:`HistoryWindow` that
            :meth:`WindowEncoder.env_transforms` gives the env.
        in_key: the window entry.
        out_key: output entry, ``keys.LATENT`` by default.

    Returns:
        a :class:`WindowEncoder` (a ``TensorDictModule``, ``in_keys == [in_key]``,
        ``out_keys == [out_key]``) whose ``.module`` is the :class:`WindowGRUEncoder`.

    Example:
        >>> from tensordict import TensorDict
        >>> zeta = make_encoder(2, 1, hidden=32, latent_dim=8)
        >>> td = TensorDict({keys.HISTORY: torch.zeros(3, 8, 4)}, batch_size=[3])
        >>> zeta(td)[keys.LATENT].shape
        torch.Size([3, 8])
    """
    if keys.is_clean_key(in_key):
        raise ValueError(f"in_key must not be a clean key, got {in_key!r}")
    net = WindowGRUEncoder(
        obs_dim=obs_dim,
        action_dim=action_dim,
        hidden=hidden,
        latent_dim=latent_dim,
        num_layers=num_layers,
    )
    return WindowEncoder(net, history=history, in_key=in_key, out_key=out_key)
