"""Checks of a recipe config, before anything is built (``validate``; the message names the
field, :class:`~recipes.errors.ConfigError`): each field's range, as a table read with the
library's one range check (``check_int`` / ``check_number``, which the constructors use
too), then the rules between fields; the rules of the variant's parts last
(``recipes/variants.py::checked_parts``)."""

from __future__ import annotations

from typing import Any

import torch
from omegaconf import OmegaConf

from cadiff_torchrl import AgentSpec
from cadiff_torchrl._utils import check_int, check_number
from recipes.config import choices
from recipes.errors import ConfigError
from recipes.errors import require as _require
from recipes.variants import checked_parts, theta_options

#: Integer fields that must be >= the given minimum.
_MIN_INT = {
    "collector.total_frames": 1,
    "collector.frames_per_batch": 1,
    "collector.num_workers": 1,
    "collector.init_random_frames": 0,
    "collector.reseed_every_frames": 0,
    "buffer.batch_size": 1,
    "buffer.size": 1,
    "buffer.burn_in": 0,
    "buffer.block_targets": 1,
    "env.norm_frames": 2,
    "network.hidden": 1,
    "network.encoder_hidden": 1,
    "network.latent_dim": 2,
    "network.history": 1,
    "adm.num_steps": 1,
    "adm.sampling_steps": 1,
    "adm.hidden": 1,
    "bisim.num_samples": 1,
    "bisim.generation_steps": 1,
    "adm.noise_every": 1,
    "eval.every_frames": 1,
    "eval.episodes": 1,
    "eval.max_steps": 1,
    "checkpoint.every_frames": 0,
    "threads": 1,
}
#: Real fields: their bounds (``check_number``'s ``gt`` / ``ge`` / ``lt`` / ``le``; finite).
_REAL_RANGE: dict[str, dict[str, float]] = {
    "env.obs_noise": dict(ge=0),
    "env.reward_noise": dict(ge=0),
    "env.own_obs_noise": dict(ge=0),
    "env.own_reward_noise": dict(ge=0),
    "bisim.state_weight": dict(gt=0),
    "bisim.reward_weight": dict(gt=0),
    "optim.gamma": dict(gt=0, lt=1),
    "optim.tau": dict(gt=0, le=1),
    "optim.utd_ratio": dict(gt=0),
    "bisim.target_tau": dict(gt=0, le=1),
    "adm.low_step_fraction": dict(ge=0, le=1),
    "adm.term_a_weight": dict(ge=0),
    "adm.guidance_weight": dict(ge=0),
    "adm.noise_momentum": dict(gt=0, le=1),
    "adm.whiten_reg": dict(gt=0),
}


def _in_range(check, name: str, value, *, unless: str | None = None, **bounds) -> None:
    """``check(name, value, **bounds)`` as a :class:`ConfigError`; ``unless``: the one other
    value the field accepts (``"auto"``, ...)."""
    if unless is not None and value == unless:
        return
    try:
        check(name, value, **bounds)
    except ValueError as error:
        raise ConfigError(str(error) + (f" (or {unless!r})" if unless else "")) from None


def validate(cfg: Any) -> AgentSpec:
    """Fails before training starts, naming the offending field; first fills
    ``env.pomdp=auto`` with the task's own mask (``default_mask``) and theta's null options
    with the variant's (``recipes/variants.py::theta_options``), so that the run's folder
    and its saved config name what it ran with. Returns the variant's parts, checked
    against the fields they read (``recipes/variants.py::checked_parts``)."""
    from cadiff_torchrl import POMDP_PRESETS, default_mask, resolve_task

    if cfg.env.pomdp == "auto":
        cfg.env.pomdp = default_mask(cfg.env.name)
    for name, value in theta_options(cfg).items():
        cfg.adm[name] = value
    get = lambda name: OmegaConf.select(cfg, name)  # noqa: E731
    for name, allowed in choices().items():
        _require(get(name) in allowed, name, f"expected one of {allowed}, got {get(name)!r}")
    for name, low in _MIN_INT.items():
        _in_range(check_int, name, get(name), low=low)
    for name, bounds in _REAL_RANGE.items():
        _in_range(check_number, name, get(name), **bounds)
    device = str(cfg.device)
    _require(
        device == "cpu" or device.startswith("cuda"),
        "device",
        f"expected 'cpu' or 'cuda', got {device!r}",
    )
    _require(
        not device.startswith("cuda") or torch.cuda.is_available(),
        "device",
        f"{device!r} requested but CUDA is not available",
    )
    try:  # a pomdp-baselines id names its mask: env.pomdp must agree (or be null)
        gym_id, pomdp = resolve_task(cfg.env.name, cfg.env.pomdp)
    except ValueError as error:
        raise ConfigError(f"env.pomdp: {error}") from None
    if pomdp is not None:
        _require(
            gym_id in POMDP_PRESETS,
            "env.name",
            f"{cfg.env.name!r} has no POMDP preset (supported: {sorted(POMDP_PRESETS)}, and "
            f"pomdp-baselines' ids such as 'HopperBLT-P-v0'); env.pomdp=null runs a task "
            "as the suite gives it (e.g. POPGym's, already partially observed)",
        )
    _require(
        cfg.adm.reward_on_path in (True, False, "auto"),
        "adm.reward_on_path",
        f"expected true, false or 'auto' (phi gated by its SURE ratio), got "
        f"{cfg.adm.reward_on_path!r}",
    )
    col, buf = cfg.collector, cfg.buffer
    _require(
        buf.batch_size <= buf.size,
        "buffer.batch_size",
        f"{buf.batch_size} is larger than buffer.size={buf.size}",
    )
    first = max(col.init_random_frames, col.frames_per_batch)
    _require(
        buf.batch_size <= first,
        "buffer.batch_size",
        f"{buf.batch_size} exceeds the frames available at the first update "
        f"(max(init_random_frames, frames_per_batch)={first})",
    )
    reseed, every, fpb = col.reseed_every_frames, cfg.checkpoint.every_frames, col.frames_per_batch
    _require(
        reseed % fpb == 0,
        "collector.reseed_every_frames",
        f"must be 0 or a multiple of collector.frames_per_batch={fpb}, got {reseed}",
    )
    _require(  # a checkpoint only where a segment ends: the period never changes the randomness
        every == 0 or (reseed > 0 and every % reseed == 0),
        "checkpoint.every_frames",
        f"must be 0 or a multiple of collector.reseed_every_frames={reseed} (checkpoints fall "
        f"on segment boundaries, where a run resumes exactly), got {every}",
    )
    stop = cfg.stop_after_frames
    _require(
        stop is None or (stop > 0 and stop % (reseed or fpb) == 0),
        "stop_after_frames",
        f"must be a positive multiple of collector.reseed_every_frames "
        f"(or of frames_per_batch when it is 0), got {stop}",
    )
    steps = cfg.adm.num_steps
    for name in ("adm.delta", "adm.reward_delta"):
        _in_range(check_int, name, get(name), unless="auto", low=0, high=steps)
    _in_range(check_number, "bisim.weight", cfg.bisim.weight, unless="auto", gt=0)
    _in_range(check_int, "adm.k0", cfg.adm.k0, unless="delta", low=1, high=steps)
    # the algorithm's own settings: "auto" takes recipes/algos.py's preset
    _in_range(check_int, "optim.policy_delay", cfg.optim.policy_delay, unless="auto", low=1)
    _in_range(check_int, "network.critic_hidden", cfg.network.critic_hidden, unless="auto", low=1)
    _in_range(check_number, "optim.lr", cfg.optim.lr, unless="auto", gt=0)
    _in_range(check_number, "optim.adam_beta1", cfg.optim.adam_beta1, unless="auto", ge=0, lt=1)
    if cfg.optim.max_grad_norm is not None:  # null: no clipping
        _in_range(check_number, "optim.max_grad_norm", cfg.optim.max_grad_norm, gt=0)
    _in_range(check_number, "optim.target_entropy", cfg.optim.target_entropy, unless="auto")
    _require(
        not cfg.network.actor_batch_renorm or cfg.algo == "crossq",
        "network.actor_batch_renorm",
        f"is CrossQ's actor layout (algo=crossq); algo={cfg.algo!r}",
    )
    return checked_parts(cfg)


__all__ = ["ConfigError", "validate"]
