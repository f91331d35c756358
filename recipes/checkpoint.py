"""Atomic checkpoints of a run, loaded with ``weights_only=True``.

Layout: ``<path>`` (a ``torch.save`` file of tensors, numbers and strings only) and, when
the replay buffer is saved, ``<path>.buffer-<frames>-<random>/`` (TorchRL's ``ReplayBuffer.dumps``:
memory-mapped tensors plus JSON metadata, no pickle), the folder the file names. A save
writes a new buffer folder first, then the file under a temporary name, renamed into
place (the commit point), then removes the folders the file does not name: a kill at any
moment leaves the previous checkpoint or the new one, each with its own buffer.
"""

from __future__ import annotations

import os
import shutil
import tempfile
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

    ``state["buffer_dir"]`` names the buffer folder (a fresh one per save, so the folder
    of the checkpoint in place is never touched before the commit) and
    ``state["buffer_len"]`` its length (checked at load time).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer_dir = ""
    if buffer is not None:
        prefix = f"{path.name}.buffer-{state['counters']['frames']}-"
        folder = Path(tempfile.mkdtemp(prefix=prefix, dir=path.parent))
        buffer.dumps(folder)
        buffer_dir = folder.name
    state = {**state, "buffer_len": -1 if buffer is None else len(buffer), "buffer_dir": buffer_dir}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # the commit point
    for old in path.parent.glob(f"{path.name}.buffer*"):
        if old.name != buffer_dir:  # older or unfinished folders, or one of the old layout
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


def identity(cfg, stats, state_dim: int) -> dict[str, Any]:
    """What a checkpoint must share with the run that resumes it (:data:`IDENTITY_FIELDS`):
    the variant, the task and its sizes (``stats``: the run's ``EnvStats``), the noise,
    delta and the encoder's layout."""
    return {
        "variant": cfg.variant,
        "algo": cfg.algo,
        "env": cfg.env.name,
        "pomdp": cfg.env.pomdp,
        "obs_dim": stats.obs_dim,
        "action_dim": stats.action_dim,
        "state_dim": state_dim,
        "obs_noise": float(cfg.env.obs_noise),
        "reward_noise": float(cfg.env.reward_noise),
        "delta": str(cfg.adm.delta),
        "history": int(cfg.network.history),
        "encoder": str(cfg.network.encoder),
    }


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


def restore(path: str | os.PathLike, state: dict[str, Any], trainer) -> dict[str, int]:
    """Load a checkpoint ``state`` (read from ``path``) into ``trainer``: its agent, optimiser,
    replay buffer, SURE gate and RNG; returns the counters (frames, updates, segment,
    last_eval_frame) for the trainer to continue from."""
    try:
        trainer.agent.load_state_dict(state["agent"])
    except RuntimeError as err:  # another layout of the agent's modules
        raise CheckpointMismatch(
            f"resume: the checkpoint's agent was written by another version of the recipe "
            f"({str(err).splitlines()[0]})"
        ) from None
    trainer.optimizer.load_state_dict(state["optimizer"])
    load_buffer(path, state, trainer.buffer)
    if trainer.sure_gate is not None:
        trainer.sure_gate.restore(trainer.agent.frontend, float(state.get("sure_gate", -1.0)))
    if trainer.state_gate is not None:
        trainer.state_gate.restore(trainer.agent.frontend, float(state.get("state_gate", -1.0)))
    torch.set_rng_state(state["rng_torch"])
    if state["rng_cuda"]:
        torch.cuda.set_rng_state_all(state["rng_cuda"])
    return dict(state["counters"])


def load_buffer(path: str | os.PathLike, state: dict[str, Any], buffer) -> None:
    """Fill ``buffer`` from the checkpoint's buffer folder, checking it belongs to ``state``."""
    if state.get("buffer_len", -1) < 0:
        return
    path = Path(path)
    buffer.loads(path.parent / state.get("buffer_dir", path.name + ".buffer"))
    if len(buffer) != state["buffer_len"]:
        raise CheckpointMismatch(
            f"resume: buffer of {str(path)!r} holds {len(buffer)} transitions, the checkpoint "
            f"expects {state['buffer_len']} (interrupted while saving?)"
        )
