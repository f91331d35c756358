"""Atomic checkpoints of a run, loaded with ``weights_only=True``.

Layout: ``<path>`` (a ``torch.save`` file of tensors, numbers and strings only) and, when
the replay buffer is saved, ``<path>.buffer/`` (TorchRL's ``ReplayBuffer.dumps``:
memory-mapped tensors plus JSON metadata, no pickle). Both are written to temporary
names and renamed into place, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import torch

#: Fields that must match between a checkpoint and the run that loads it.
IDENTITY_FIELDS = ("variant", "env", "pomdp", "obs_dim", "action_dim", "state_dim")


class CheckpointMismatch(ValueError):
    """The checkpoint was written by a run of another env, variant or shape."""


def save(path: str | os.PathLike, state: dict[str, Any], buffer=None) -> None:
    """Write ``state`` (and the replay ``buffer``) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if buffer is not None:
        _replace_dir(path.with_name(path.name + ".buffer"), buffer.dumps)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def _replace_dir(final: Path, write) -> None:
    tmp = final.with_name(final.name + ".tmp")
    old = final.with_name(final.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    write(tmp)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def load(path: str | os.PathLike, identity: dict[str, Any], buffer=None) -> dict[str, Any]:
    """Load a checkpoint safely and refuse one whose identity differs from ``identity``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"resume: no checkpoint at {str(path)!r}")
    state = torch.load(path, weights_only=True, map_location="cpu")
    saved = state.get("identity", {})
    diffs = [
        f"{k}: checkpoint {saved.get(k)!r} vs run {identity[k]!r}"
        for k in IDENTITY_FIELDS
        if saved.get(k) != identity[k]
    ]
    if diffs:
        raise CheckpointMismatch(
            f"resume: checkpoint {str(path)!r} is from another run ({'; '.join(diffs)})"
        )
    if buffer is not None and state.get("has_buffer", False):
        buffer.loads(path.with_name(path.name + ".buffer"))
    return state
