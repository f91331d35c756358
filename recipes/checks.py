"""Checks of a recipe config: each field's range and the rules between fields, before
anything is built (``validate``; the message names the field)."""

from __future__ import annotations

import math
from typing import Any

import torch
from omegaconf import OmegaConf

from recipes.config import choices


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


class ConfigError(ValueError):
    """A config field is invalid; the message names the field."""


def _require(ok: bool, field_name: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{field_name}: {message}")


#: Integer fields that must be >= the given minimum.
_MIN_INT = {
    "collector.total_frames": 1,
    "collector.frames_per_batch": 1,
    "collector.num_workers": 1,
    "collector.init_random_frames": 0,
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
#: Float fields: (low, high, low_closed, high_closed).
_FLOAT_RANGE = {
    "env.obs_noise": (0.0, math.inf, True, False),
    "env.reward_noise": (0.0, math.inf, True, False),
    "env.own_obs_noise": (0.0, math.inf, True, False),
    "env.own_reward_noise": (0.0, math.inf, True, False),
    "bisim.state_weight": (0.0, math.inf, False, False),
    "bisim.reward_weight": (0.0, math.inf, False, False),
    "optim.gamma": (0.0, 1.0, False, False),
    "optim.tau": (0.0, 1.0, False, True),
    "optim.utd_ratio": (0.0, math.inf, False, False),
    "bisim.target_tau": (0.0, 1.0, False, True),
    "adm.low_step_fraction": (0.0, 1.0, True, True),
    "adm.term_a_weight": (0.0, math.inf, True, False),
    "adm.guidance_weight": (0.0, math.inf, True, False),
    "adm.noise_momentum": (0.0, 1.0, False, True),
    "adm.whiten_reg": (0.0, math.inf, False, False),
}


def validate(cfg: Any) -> None:
    """Fails before training starts, naming the offending field."""
    from cadiff_torchrl import POMDP_PRESETS
    from cadiff_torchrl.objectives.bisimulation import check_bisimulation_weights
    from recipes.variants import components

    get = lambda name: OmegaConf.select(cfg, name)  # noqa: E731
    for name, allowed in choices().items():
        _require(get(name) in allowed, name, f"expected one of {allowed}, got {get(name)!r}")
    for name, low in _MIN_INT.items():
        value = get(name)
        _require(
            isinstance(value, int) and value >= low, name, f"must be an int >= {low}, got {value!r}"
        )
    for name, (low, high, low_closed, high_closed) in _FLOAT_RANGE.items():
        value = float(get(name))
        ok = (low <= value if low_closed else low < value) and (
            value <= high if high_closed else value < high
        )
        interval = f"{'[' if low_closed else '('}{low}, {high}{']' if high_closed else ')'}"
        _require(ok, name, f"must be in {interval}, got {value}")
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
    if cfg.env.pomdp is not None:
        _require(
            cfg.env.name in POMDP_PRESETS,
            "env.name",
            f"{cfg.env.name!r} has no POMDP preset; supported: {sorted(POMDP_PRESETS)}",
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
    every, fpb = cfg.checkpoint.every_frames, col.frames_per_batch
    _require(
        every % fpb == 0,
        "checkpoint.every_frames",
        f"must be 0 or a multiple of collector.frames_per_batch={fpb}, got {every}",
    )
    stop = cfg.stop_after_frames
    _require(
        stop is None or (stop > 0 and stop % (every or col.frames_per_batch) == 0),
        "stop_after_frames",
        f"must be a positive multiple of checkpoint.every_frames "
        f"(or of frames_per_batch when it is 0), got {stop}",
    )
    for name in ("adm.delta", "adm.reward_delta"):
        delta = get(name)
        _require(
            delta == "auto" or (isinstance(delta, int) and 0 <= delta <= cfg.adm.num_steps),
            name,
            f"expected 'auto' or an int in [0, adm.num_steps={cfg.adm.num_steps}], got {delta!r}",
        )
    weight = cfg.bisim.weight
    _require(
        weight == "auto" or (isinstance(weight, int | float) and 0 < weight < math.inf),
        "bisim.weight",
        f"expected 'auto' or a number > 0, got {weight!r}",
    )
    k0 = cfg.adm.k0
    _require(
        k0 == "delta" or (isinstance(k0, int) and 1 <= k0 <= cfg.adm.num_steps),
        "adm.k0",
        f"expected 'delta' or an int in [1, adm.num_steps={cfg.adm.num_steps}], got {k0!r}",
    )
    parts = components(cfg.variant, cfg.bisim.form)
    if parts.encoder and cfg.network.encoder == "recurrent":
        _require(
            buf.batch_size % buf.block_targets == 0,
            "buffer.batch_size",
            f"must be a multiple of buffer.block_targets={buf.block_targets} (the recurrent "
            f"encoder trains on blocks), got {buf.batch_size}",
        )
        per_stream = first // col.num_workers
        _require(
            per_stream >= buf.burn_in + buf.block_targets,
            "buffer.burn_in",
            f"burn_in + block_targets = {buf.burn_in + buf.block_targets} steps exceed the "
            f"{per_stream} steps per stream available at the first update",
        )
    _require(
        cfg.zeta_grad != "bisim" or (parts.encoder and parts.bisim is not None),
        "zeta_grad",
        f"'bisim' trains zeta by the bisimulation loss alone, which variant={cfg.variant!r} "
        "does not have (the encoder would never learn)",
    )
    if parts.bisim == "pairwise":  # c_r, c_s weigh the pairwise form only
        try:
            check_bisimulation_weights(cfg.bisim.c_r, cfg.bisim.c_s, cfg.optim.gamma)
        except ValueError as err:
            raise ConfigError(f"bisim.c_r/c_s: {err}") from None
    for name, ok, expected in (
        ("optim.policy_delay", lambda v: _is_int(v) and v >= 1, "an int >= 1"),
        ("network.critic_hidden", lambda v: _is_int(v) and v >= 1, "an int >= 1"),
        ("optim.lr", lambda v: _is_number(v) and 0 < v < math.inf, "a number > 0"),
        ("optim.adam_beta1", lambda v: _is_number(v) and 0 <= v < 1, "a number in [0, 1)"),
    ):
        value = get(name)
        _require(
            value == "auto" or ok(value), name, f"expected 'auto' or {expected}, got {value!r}"
        )
    clip = cfg.optim.max_grad_norm
    _require(
        clip is None or (_is_number(clip) and 0 < clip < math.inf),
        "optim.max_grad_norm",
        f"expected null (no clipping) or a number > 0, got {clip!r}",
    )
    target = cfg.optim.target_entropy
    _require(
        target == "auto" or isinstance(target, int | float),
        "optim.target_entropy",
        f"expected 'auto' or a number, got {target!r}",
    )
