"""Replay as the front-end's encoder needs it (:class:`FrontEndReplayBuffer`), and replay of
consecutive steps for the recurrent encoder (docs/encoder.md).

The buffer stores each step once (no history windows): a 2-D TorchRL storage
``[time, stream]`` (``LazyTensorStorage(size, ndim=2)`` or ``LazyMemmapStorage``, extended
with collector batches ``[streams, time]``; a 1-D storage holds one stream). The
:class:`BlockSampler` draws blocks of ``burn_in + targets`` consecutive steps of one stream;
the encoder runs over each block once and the losses train on its last ``targets`` rows.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int

__all__ = ["EPHEMERAL_KEYS", "BlockSampler", "FrontEndReplayBuffer", "storable"]

#: Entries written by the acting policy that the update recomputes: not stored.
EPHEMERAL_KEYS = (keys.STATE_DENOISED, keys.LATENT, keys.ACTOR_LATENT, "loc", "scale", "collector")
#: The recurrent encoders' carried states (the critic's, the actor's own)...
_STATES = (keys.RECURRENT_STATE, keys.RECURRENT_STATE_OUT, keys.ACTOR_STATE, keys.ACTOR_STATE_OUT)
#: ...at the root and under "next", and the guidance an update recomputes for "next".
_RECURRENT_EPHEMERAL: tuple[NestedKey, ...] = (
    *_STATES,
    *[(keys.NEXT, state) for state in _STATES],
    (keys.NEXT, keys.IS_INIT),
    (keys.NEXT, keys.PREV_STATE_DENOISED),
    (keys.NEXT, keys.PREV_ACTION),
)


def storable(data: TensorDictBase, *, streams: bool = False) -> TensorDictBase:
    """A collector batch as the replay buffer stores it: flattened to transitions, or with
    ``streams`` as ``[stream, time]`` (the recurrent encoder's blocks, theta's stored guidance
    in float16: docs/encoder.md); without what the update recomputes and the clean copies
    (evaluation only: no training code may read them, docs/method.md §1)."""
    clean = [k for k in data.keys(True, True) if keys.is_clean_key(k)]
    drop: list[NestedKey] = [*EPHEMERAL_KEYS, *[(keys.NEXT, k) for k in EPHEMERAL_KEYS], *clean]
    drop.append((keys.NEXT, keys.PREV_WINDOW))  # rebuilt from the root (next_window)
    if not streams:
        return data.reshape(-1).exclude(*drop)
    data = data if data.ndim == 2 else data.reshape(1, -1)
    data = data.exclude(*drop, *_RECURRENT_EPHEMERAL)
    # theta's guidance, O(1) values: half precision (zeta's previous latent at t + 1 too:
    # theta on o_{t+1} reads it before the update's zeta has run)
    for key in (keys.PREV_STATE_DENOISED, keys.PREV_LATENT, (keys.NEXT, keys.PREV_LATENT)):
        if key in data.keys(True):
            data.set(key, data.get(key).half())
    return data


class FrontEndReplayBuffer(TensorDictReplayBuffer):
    """The replay a front-end's encoder needs (``AgentSpec.replay``): uniform transitions, or
    with ``blocks=(burn_in, targets)`` the recurrent encoder's blocks of consecutive steps
    (:class:`BlockSampler` on a ``[time, stream]`` storage). :meth:`store` keeps a collector
    batch as it must be kept, :meth:`sample_batch` returns what the front-end reads.

    Args:
        size: steps the storage holds.
        batch_size: trained transitions per batch (with ``blocks``: a multiple of targets).
        blocks: ``(burn_in, targets)``, or None for transitions.
        memmap: a memory-mapped storage (in ``scratch_dir``, default a fresh temp folder).
    """

    def __init__(
        self,
        size: int,
        batch_size: int,
        *,
        blocks: tuple[int, int] | None = None,
        memmap: bool = False,
        scratch_dir: str | None = None,
    ) -> None:
        ndim = 1 if blocks is None else 2
        if memmap:
            scratch = scratch_dir or tempfile.mkdtemp(prefix="cadiff_rb_")
            storage: Storage = LazyMemmapStorage(size, scratch_dir=scratch, ndim=ndim)
        else:
            storage = LazyTensorStorage(size, ndim=ndim)
        if blocks is None:
            super().__init__(storage=storage, batch_size=batch_size)
            return
        sampler = BlockSampler(burn_in=blocks[0], targets=blocks[1])
        if batch_size % sampler.targets:
            raise ValueError(f"batch_size must be a multiple of targets={blocks[1]}: {batch_size}")
        rows = batch_size // sampler.targets * sampler.block_len
        super().__init__(storage=storage, sampler=sampler, batch_size=rows)

    @property
    def blocks(self) -> bool:
        return isinstance(self.sampler, BlockSampler)

    def store(self, data: TensorDictBase) -> None:
        """Extend with a collector batch (or rollout), without what an update recomputes
        (:func:`storable`)."""
        self.extend(storable(data, streams=self.blocks))

    def sample_batch(self, batch_size: int | None = None) -> TensorDictBase:
        """One batch of ``batch_size`` trained transitions (default: the buffer's):
        ``[batch_size]`` transitions, or ``[blocks, block_len]`` blocks whose last ``targets``
        rows are trained on."""
        sampler = self.sampler
        if not isinstance(sampler, BlockSampler):
            return self.sample(batch_size)
        rows = None if batch_size is None else batch_size // sampler.targets * sampler.block_len
        return self.sample(rows).reshape(-1, sampler.block_len)


class BlockSampler(Sampler):
    """Blocks of ``block_len = burn_in + targets`` consecutive steps, uniformly over streams
    and start times.

    A block never crosses the write cursor (where the newest row is followed by the
    oldest), so its rows are consecutive steps of one stream; episode starts inside a block
    are marked by the stored ``is_init``. The replay buffer's ``batch_size`` counts rows
    (``num_blocks * block_len``); its sample is flat, ``sample.reshape(-1, block_len)``
    gives the blocks, and ``[:, burn_in:]`` the rows the losses train on.

    Args:
        burn_in: context rows before the targets (>= 0).
        targets: rows per block that the losses train on (>= 1).

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100, ndim=2),
        ...     sampler=BlockSampler(burn_in=2, targets=3), batch_size=10)
        >>> rb.extend(TensorDict({"t": torch.arange(20.).expand(2, 20)}, batch_size=[2, 20]))
        >>> blocks = rb.sample().reshape(-1, 5)["t"]
        >>> bool((blocks.diff(dim=1) == 1).all())
        True
    """

    def __init__(self, *, burn_in: int, targets: int) -> None:
        super().__init__()
        check_int("burn_in", burn_in, low=0)
        check_int("targets", targets)
        self.burn_in, self.targets = burn_in, targets
        self.block_len = burn_in + targets
        self._cursor = -1  # the last time index written

    def extend(self, index: torch.Tensor) -> None:
        time = index[..., 0] if index.ndim == 2 else index
        if time.numel():
            self._cursor = int(time.reshape(-1)[-1])

    def add(self, index: int) -> None:
        raise RuntimeError("BlockSampler needs whole collector batches: use extend, not add")

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        if batch_size % self.block_len:
            raise ValueError(
                f"batch_size must be a multiple of block_len={self.block_len} "
                f"(burn_in {self.burn_in} + targets {self.targets}), got {batch_size}"
            )
        if storage.ndim not in (1, 2):
            raise ValueError(f"BlockSampler needs a 1-D or 2-D storage, got ndim={storage.ndim}")
        if storage.ndim == 1:
            steps, streams = len(storage), 1
        else:
            steps, streams = (int(s) for s in storage.shape[:2]) if len(storage) else (0, 0)
        if steps < self.block_len:
            raise RuntimeError(
                f"BlockSampler needs at least block_len={self.block_len} steps per stream, "
                f"the buffer holds {steps}"
            )
        blocks = batch_size // self.block_len
        oldest = (self._cursor + 1) % steps  # 0 until the buffer wraps
        start = torch.randint(0, steps - self.block_len + 1, (blocks, 1))
        time = (oldest + start + torch.arange(self.block_len)) % steps
        if storage.ndim == 1:
            return time.reshape(-1), {}
        stream = torch.randint(0, streams, (blocks, 1)).expand(-1, self.block_len)
        return (time.reshape(-1), stream.reshape(-1)), {}

    def _empty(self) -> None:
        self._cursor = -1

    def state_dict(self) -> dict[str, Any]:
        return {"cursor": self._cursor}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._cursor = int(state_dict["cursor"])

    def dumps(self, path) -> None:
        """Write the cursor into the folder ``path`` (``ReplayBuffer.dumps`` calls this)."""
        folder = Path(path)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "block_sampler.json").write_text(json.dumps(self.state_dict()))

    def loads(self, path) -> None:
        self.load_state_dict(json.loads((Path(path) / "block_sampler.json").read_text()))
