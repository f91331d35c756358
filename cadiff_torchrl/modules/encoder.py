"""Recurrent encoder ``zeta``: a GRU over a fixed history window (docs/method.md §3).

``zeta`` maps the window of the last ``H`` (observation, previous action) rows (built by
:class:`~cadiff_torchrl.envs.history.HistoryWindow`) to the noised causal state
``s_tilde_t`` (paper §IV: "an RNN zeta(o_t) approximates P(s_tilde_t | o_t)"). The output
head is layer-normalised without affine parameters, so ``s_tilde`` has per-sample mean 0
and RMS 1: the normalised units the ADM expects (docs/method.md §2).

Design choice (window + transforms rather than a collector-carried ``GRUModule`` state)
and its measured cost and effect: ``docs/encoder.md``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite, check_positive_int
from cadiff_torchrl.envs.history import history_row_dim

__all__ = [
    "WindowGRUEncoder",
    "encode_transitions",
    "make_encoder",
]


def check_encoder_sizes(**sizes: int) -> None:
    """Every size an int >= 1, ``latent_dim`` >= 2 (the layer-normalised head)."""
    for name, value in sizes.items():
        check_positive_int(name, value)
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


def make_encoder(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: int = 64,
    latent_dim: int = 16,
    num_layers: int = 1,
    in_key: NestedKey = keys.HISTORY,
    out_key: NestedKey = keys.LATENT,
) -> TensorDictModule:
    """Build ``zeta`` as a ``TensorDictModule`` reading the window, writing ``s_tilde``.

    Args:
        obs_dim: observation width (after masking).
        action_dim: action width.
        hidden: GRU hidden size.
        latent_dim: width of ``s_tilde``.
        num_layers: GRU layers.
        in_key: window entry written by :func:`encoder_transforms`.
        out_key: output entry, ``keys.LATENT`` by default.

    Returns:
        ``TensorDictModule`` with ``in_keys == [in_key]`` and ``out_keys == [out_key]``;
        its ``.module`` is the :class:`WindowGRUEncoder`.

    Example:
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
    return TensorDictModule(net, in_keys=[in_key], out_keys=[out_key])


def encode_transitions(
    encoder: TensorDictModuleBase, batch: TensorDictBase
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run ``encoder`` on ``o_t`` and ``o_{t+1}`` of a transition batch in one call.

    Reads the encoder's ``in_keys`` at the root and under ``"next"``; ``batch`` is not
    modified. Gradients flow to the encoder's parameters.

    Args:
        encoder: module whose single out_key is the latent (e.g. :func:`make_encoder`).
        batch: transitions of batch size ``[*B]`` (``[B]`` or ``[B, T]``).

    Returns:
        ``(s_tilde_t, s_tilde_{t+1})``, each ``(*B, latent_dim)``.
    """
    if len(encoder.out_keys) != 1:
        raise ValueError(f"encoder must have one out_key, got {encoder.out_keys}")
    stacked = {
        key: torch.stack([batch.get(key), batch.get(unravel_key((keys.NEXT, key)))], dim=0)
        for key in encoder.in_keys
    }
    pair = TensorDict(stacked, batch_size=[2, *batch.batch_size])
    out = encoder(pair).get(encoder.out_keys[0])
    return out[0], out[1]
