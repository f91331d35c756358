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
from torchrl.envs import InitTracker
from torchrl.envs.transforms import Transform

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite, check_int
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.modules.encoder import check_encoder_sizes, episode_start
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator

__all__ = ["RecurrentEncoder", "RecurrentGRUEncoder", "encode_blocks", "make_recurrent_encoder"]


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


class RecurrentEncoder(TensorDictModule):
    """``zeta`` carried over the episode: the :class:`~cadiff_torchrl.modules.encoder.Encoder`
    interface over a :class:`RecurrentGRUEncoder`. Acting reads ``observation``,
    ``prev_action`` and the carried ``encoder_state``; a replay batch is ``(N, T)`` blocks of
    consecutive steps (:class:`~cadiff_torchrl.replay.BlockSampler`) of which the rows after
    the first ``burn_in`` are the transitions trained on."""

    module: RecurrentGRUEncoder

    def __init__(
        self,
        net: RecurrentGRUEncoder,
        *,
        burn_in: int,
        out_key: NestedKey,
        state_keys: tuple[NestedKey, NestedKey] = (keys.RECURRENT_STATE, keys.RECURRENT_STATE_OUT),
        obs_key: NestedKey = keys.OBSERVATION,
    ) -> None:
        check_int("burn_in", burn_in, low=0)
        state_in, state_out = state_keys
        super().__init__(
            net,
            in_keys=[obs_key, keys.PREV_ACTION, state_in],
            out_keys=[out_key, state_out],
        )
        self.burn_in = burn_in

    def env_transforms(self) -> list[Transform]:
        """TorchRL's ``InitTracker`` (``is_init``) and a :class:`CarryForward` of the state
        ``encoder_state_out`` -> ``encoder_state`` (zeros at reset). The carried
        ``prev_action`` it also reads is the front-end's to add (theta reads it too)."""
        hidden, state_in, state_out = self.module.hidden, self.in_keys[2], self.out_keys[1]
        return [
            InitTracker(init_key=keys.IS_INIT),
            CarryForward(state_out, state_in, shape=(hidden,)),
        ]

    def _check_blocks(self, batch: TensorDictBase) -> None:
        if batch.ndim != 2 or batch.shape[1] <= self.burn_in:
            raise ValueError(
                f"a recurrent encoder reads (N, T) blocks of consecutive steps with "
                f"T > burn_in={self.burn_in} (BlockSampler: sample.reshape(-1, block_len)), "
                f"got batch_size {list(batch.batch_size)}"
            )

    def _targets(self, blocks: TensorDictBase) -> tuple[Tensor, Tensor]:
        return encode_blocks(self.module, blocks, self.burn_in, obs_key=self.in_keys[0])

    def replay(
        self, batch: TensorDictBase, with_next: bool = True
    ) -> tuple[TensorDictBase, Tensor, Tensor | None]:
        """One GRU pass over each block gives ``h_t`` of its rows ``[:, burn_in:]`` (the
        transitions returned, flattened); one more step on ``("next", observation)`` and
        ``a_t`` gives ``s_tilde_{t+1}``."""
        self._check_blocks(batch)
        s_t, h_t = self._targets(batch)
        rows = batch[:, self.burn_in :].reshape(-1)
        s_t, h_t = s_t.reshape(rows.numel(), -1), h_t.reshape(rows.numel(), -1)
        if not with_next:
            return rows, s_t, None
        with torch.no_grad():
            s_next, _ = self.module(
                rows.get((keys.NEXT, self.in_keys[0])), rows.get(keys.ACTION), h_t
            )
        return rows, s_t, s_next

    def estimate_noise(self, batch: TensorDictBase, estimator: LatentNoiseEstimator) -> float:
        """zeta's response on the target rows to one draw of the observation noise added to
        every row of the blocks."""
        self._check_blocks(batch)
        obs = batch.get(self.in_keys[0])
        std = estimator.obs_noise_std.to(obs)
        bumped = batch.clone(False).set(self.in_keys[0], obs + std * torch.randn_like(obs))
        response = self._targets(bumped)[0]
        return estimator.fold(response - self._targets(batch)[0])

    def episode_latents(self, observation: Tensor, action: Tensor) -> Tensor:
        """The GRU carried from the episode's reset, as acting runs it."""
        net = self.module
        is_init = episode_start(observation)
        prev = _previous(action)
        return net.latent(net.sequence(observation[None], prev[None], is_init[None])[0])

    def replay_latents(self, observation: Tensor, action: Tensor) -> Tensor | None:
        """Rows ``t >= burn_in`` as an update computes them: the GRU started ``burn_in``
        steps back from a zero state (None for an episode of at most ``burn_in`` rows)."""
        if observation.shape[0] <= self.burn_in:
            return None
        net, width = self.module, self.burn_in + 1  # each row t with the burn_in rows before it
        obs = observation.unfold(0, width, 1).movedim(-1, 1)
        prev = _previous(action).unfold(0, width, 1).movedim(-1, 1)
        h = net.sequence(obs, prev, torch.zeros(obs.shape[:2], dtype=torch.bool))[:, -1]
        return net.latent(h)


def encode_blocks(
    net: RecurrentGRUEncoder,
    blocks: TensorDictBase,
    burn_in: int,
    obs_key: NestedKey = keys.OBSERVATION,
) -> tuple[Tensor, Tensor]:
    """``(s_tilde_t, h_t)`` of the target rows ``blocks[:, burn_in:]`` of ``(N, T)`` blocks
    (``obs_key``, ``prev_action``, ``is_init``), each ``(N, T - burn_in, ...)``: one GRU
    pass over the blocks."""
    h = net.sequence(
        blocks.get(obs_key),
        blocks.get(keys.PREV_ACTION),
        blocks.get(keys.IS_INIT).reshape(blocks.batch_size),
    )[:, burn_in:]
    return net.latent(h), h


def _previous(action: Tensor) -> Tensor:
    """``a_{t-1}`` of an episode's rows (zeros at its first row)."""
    return torch.cat([torch.zeros_like(action[:1]), action[:-1]])


def make_recurrent_encoder(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: int = 64,
    latent_dim: int = 16,
    burn_in: int = 0,
    out_key: NestedKey = keys.LATENT,
    state_keys: tuple[NestedKey, NestedKey] = (keys.RECURRENT_STATE, keys.RECURRENT_STATE_OUT),
    obs_key: NestedKey = keys.OBSERVATION,
) -> RecurrentEncoder:
    """``zeta`` carried over the episode: reads ``observation``, ``prev_action`` and the
    carried ``encoder_state`` (:data:`keys.RECURRENT_STATE`), writes ``out_key`` and
    ``encoder_state_out`` (``h_t``, carried into the next step by the transforms of
    :meth:`RecurrentEncoder.env_transforms`); an update replays ``(N, T)`` blocks whose
    first ``burn_in`` rows are context (``BlockSampler(burn_in=...)``). ``state_keys``:
    the carried state's ``(h_{t-1}, h_t)`` entries (another pair for a second encoder, e.g.
    the actor's own: ``keys.ACTOR_STATE, keys.ACTOR_STATE_OUT``); ``obs_key``: what it
    reads as the observation (theta's output when theta denoises the observation first).

    Returns:
        a :class:`RecurrentEncoder` (a ``TensorDictModule``) whose ``.module`` is a
        :class:`RecurrentGRUEncoder`.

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
    return RecurrentEncoder(
        net, burn_in=burn_in, out_key=out_key, state_keys=state_keys, obs_key=obs_key
    )
