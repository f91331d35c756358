"""Recurrent encoder ``zeta``: a GRU carried over the episode (docs/encoder.md).

Acting runs one GRU step per env step: ``h_t = GRU(h_{t-1}, [o_t, a_{t-1}])`` with
``h_{t-1}`` carried by :class:`~cadiff_torchrl.envs.carry.CarryForward` (zeros at reset),
and ``s_tilde_t = LayerNorm(head(h_t))`` (no affine parameters: mean 0, RMS 1, the units the
ADM expects, docs/method.md §2).

An update runs the *same* GRU over blocks of consecutive stored steps
(:class:`~cadiff_torchrl.replay.BlockSampler`): ``burn_in`` context rows, then the target
rows, in one ``nn.GRU`` call, the hidden state reset to zero wherever ``is_init`` is set.
A target row's latent is the acting-time latent exactly when its episode starts inside the
block; otherwise it is the acting function started ``burn_in`` (or more) steps back from a
zero state (the gap is measured in docs/encoder.md). ``s_tilde_{t+1}`` is one more GRU step
from ``h_t`` on the stored ``("next", observation)`` and ``a_t``, so it is exact at episode
ends too. Nothing of the hidden state is stored in the replay buffer.
"""

from __future__ import annotations

from typing import cast

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite
from cadiff_torchrl.modules.encoder import check_encoder_sizes

__all__ = ["RecurrentGRUEncoder", "encode_blocks", "make_recurrent_encoder"]


class RecurrentGRUEncoder(nn.Module):
    """One-layer GRU over ``[o_t, a_{t-1}]`` rows, then ``LayerNorm(Linear(h))``.

    Args:
        obs_dim: observation width.
        action_dim: action width.
        hidden: GRU hidden size (the carried state's width).
        latent_dim: width of ``s_tilde`` (>= 2, for the layer-normalised head).

    Example:
        >>> net = RecurrentGRUEncoder(obs_dim=2, action_dim=1, hidden=32, latent_dim=8)
        >>> z, h = net(torch.zeros(5, 2), torch.zeros(5, 1), torch.zeros(5, 32))
        >>> z.shape, h.shape
        (torch.Size([5, 8]), torch.Size([5, 32]))
    """

    def __init__(
        self, *, obs_dim: int, action_dim: int, hidden: int = 64, latent_dim: int = 16
    ) -> None:
        super().__init__()
        check_encoder_sizes(
            obs_dim=obs_dim, action_dim=action_dim, hidden=hidden, latent_dim=latent_dim
        )
        self.obs_dim, self.action_dim, self.hidden = obs_dim, action_dim, hidden
        self.gru = nn.GRU(obs_dim + action_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, latent_dim)
        self.norm = nn.LayerNorm(latent_dim, elementwise_affine=False)

    def latent(self, h: Tensor) -> Tensor:
        """``s_tilde = LayerNorm(head(h))`` of hidden states ``(*batch, hidden)``."""
        return self.norm(self.head(h))

    def _rows(self, obs: Tensor, prev_action: Tensor) -> Tensor:
        named = (("observation", obs, self.obs_dim), ("prev_action", prev_action, self.action_dim))
        for name, value, width in named:
            if value.shape[-1:] != (width,):
                raise ValueError(f"{name} must have last dim {width}, got {tuple(value.shape)}")
        rows = torch.cat([obs, prev_action.to(obs.dtype)], dim=-1)
        try:
            check_finite("rows", rows)  # one check; on failure, name the input
        except ValueError:
            for name, value, _ in named:
                check_finite(name, value)
            raise
        return rows

    def forward(self, obs: Tensor, prev_action: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """One step (acting): ``(s_tilde_t, h_t)`` from ``o_t``, ``a_{t-1}`` and ``h_{t-1}``.

        Args:
            obs: ``(*batch, obs_dim)``.
            prev_action: ``(*batch, action_dim)``.
            state: ``h_{t-1}``, ``(*batch, hidden)`` (zeros at an episode start).
        """
        rows = self._rows(obs, prev_action)
        if state.shape[-1:] != (self.hidden,) or state.shape[:-1] != rows.shape[:-1]:
            raise ValueError(
                f"state must have shape {(*rows.shape[:-1], self.hidden)}, got {tuple(state.shape)}"
            )
        weights = cast("list[Tensor]", self.gru.all_weights[0])  # w_ih, w_hh, b_ih, b_hh
        h = torch.gru_cell(  # one step of self.gru, in half nn.GRU's ops
            rows.reshape(-1, rows.shape[-1]),
            state.reshape(-1, self.hidden).to(rows.dtype),
            *weights,
        ).reshape(*rows.shape[:-1], self.hidden)
        return self.latent(h), h

    def sequence(self, obs: Tensor, prev_action: Tensor, is_init: Tensor) -> Tensor:
        """Hidden states ``h`` of blocks ``(N, T, ...)`` of consecutive steps, from a zero
        state at each block's first row and wherever ``is_init`` (``(N, T)``) is set.

        One ``nn.GRU`` call: blocks are cut at their resets into segments, right-padded
        (a GRU is causal, the padding never reaches a real row) and run as one batch.

        Returns:
            ``(N, T, hidden)``.
        """
        rows = self._rows(obs, prev_action)
        if rows.ndim != 3 or is_init.shape != rows.shape[:2]:
            raise ValueError(
                f"blocks must be (N, T, ...) with is_init (N, T), got rows {tuple(rows.shape)} "
                f"and is_init {tuple(is_init.shape)}"
            )
        n, t, f = rows.shape
        if not bool(is_init[:, 1:].any()):  # no reset inside a block: the blocks as they are
            out, _ = self.gru(rows)
            return out
        start = is_init.clone()
        start[:, 0] = True
        flat_start = start.reshape(-1)
        segment = flat_start.cumsum(0) - 1  # segment of every row
        first = torch.nonzero(flat_start).squeeze(-1)  # the flat row each segment starts at
        offset = torch.arange(n * t, device=rows.device) - first[segment]
        padded = rows.new_zeros(first.numel(), t, f)
        padded[segment, offset] = rows.reshape(n * t, f)
        out, _ = self.gru(padded)
        return out[segment, offset].reshape(n, t, self.hidden)


def make_recurrent_encoder(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: int = 64,
    latent_dim: int = 16,
    out_key: NestedKey = keys.LATENT,
) -> TensorDictModule:
    """``zeta`` as a ``TensorDictModule`` for acting: reads ``observation``, ``prev_action``
    and the carried ``encoder_state`` (:data:`keys.RECURRENT_STATE`), writes ``out_key`` and
    ``encoder_state_out`` (``h_t``, carried into the next step by ``make_env``).

    Its ``.module`` is a :class:`RecurrentGRUEncoder`; an update calls
    :meth:`RecurrentGRUEncoder.sequence` on replayed blocks.

    Example:
        >>> from tensordict import TensorDict
        >>> zeta = make_recurrent_encoder(2, 1, hidden=32, latent_dim=8)
        >>> td = TensorDict({"observation": torch.zeros(3, 2), "prev_action": torch.zeros(3, 1),
        ...     "encoder_state": torch.zeros(3, 32)}, batch_size=[3])
        >>> zeta(td)["latent"].shape
        torch.Size([3, 8])
    """
    net = RecurrentGRUEncoder(
        obs_dim=obs_dim, action_dim=action_dim, hidden=hidden, latent_dim=latent_dim
    )
    return TensorDictModule(
        net,
        in_keys=[keys.OBSERVATION, keys.PREV_ACTION, keys.RECURRENT_STATE],
        out_keys=[out_key, keys.RECURRENT_STATE_OUT],
    )


def encode_blocks(
    net: RecurrentGRUEncoder, blocks: TensorDictBase, burn_in: int
) -> tuple[Tensor, Tensor]:
    """``(s_tilde_t, h_t)`` of the target rows ``blocks[:, burn_in:]`` of ``(N, T)`` blocks
    (``observation``, ``prev_action``, ``is_init``), each ``(N, T - burn_in, ...)``."""
    h = net.sequence(
        blocks.get(keys.OBSERVATION),
        blocks.get(keys.PREV_ACTION),
        blocks.get(keys.IS_INIT).reshape(blocks.batch_size),
    )[:, burn_in:]
    return net.latent(h), h
