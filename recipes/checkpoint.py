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
IDENTITY_FIELDS = (
    "variant",
    "algo",
    "env",
    "pomdp",
    "obs_noise",
    "reward_noise",
    "delta",
    "history",
    "encoder",
    "obs_dim",
    "action_dim",
    "state_dim",
)


class CheckpointMismatch(ValueError):
    """The checkpoint was written by a run of another env, variant or shape."""


def save(path: str | os.PathLike, state: dict[str, Any], buffer=None) -> None:
    """Write ``state`` (and the replay ``buffer``) atomically to ``path``.

    The buffer folder is replaced first; ``state["buffer_len"]`` records its length so
    that a crash between the two renames is detected at load time.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {**state, "buffer_len": -1 if buffer is None else len(buffer)}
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


def read(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint file safely (``weights_only=True``, onto the CPU)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"resume: no checkpoint at {str(path)!r}")
    state = torch.load(path, weights_only=True, map_location="cpu")
    if "env_stats" not in state:  # written before the agent was split into front-end + loss
        raise CheckpointMismatch(
            f"resume: checkpoint {str(path)!r} has no 'env_stats': it was written by an older "
            "version of the recipe, whose agent layout this one cannot load"
        )
    return state


def verify(path: str | os.PathLike, state: dict[str, Any], identity: dict[str, Any]) -> None:
    """Refuse a checkpoint whose identity differs from the run's ``identity``."""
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


def load_buffer(path: str | os.PathLike, state: dict[str, Any], buffer) -> None:
    """Fill ``buffer`` from the checkpoint's buffer folder, checking it belongs to ``state``."""
    if state.get("buffer_len", -1) < 0:
        return
    path = Path(path)
    buffer.loads(path.with_name(path.name + ".buffer"))
    if len(buffer) != state["buffer_len"]:
        raise CheckpointMismatch(
            f"resume: buffer of {str(path)!r} holds {len(buffer)} transitions, the checkpoint "
            f"expects {state['buffer_len']} (interrupted while saving?)"
        )
