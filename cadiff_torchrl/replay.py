"""Replay of consecutive steps for the recurrent encoder (docs/encoder.md).

The buffer stores each step once (no history windows): a 2-D TorchRL storage
``[time, stream]`` (``LazyTensorStorage(size, ndim=2)`` or ``LazyMemmapStorage``, extended
with collector batches ``[streams, time]``; a 1-D storage holds one stream). The
:class:`BlockSampler` draws blocks of ``burn_in + targets`` consecutive steps of one stream;
the encoder runs over each block once and the losses train on its last ``targets`` rows.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from cadiff_torchrl._utils import check_int

__all__ = ["BlockSampler"]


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
