"""Typed config of ``recipes/sac_cadiff.py`` (hydra structured configs), presets and checks.

Defaults: the paper's hyperparameters (SPEC §5, Table II) on HopperBulletEnv-v0-P with
noise 0.5, on a frame budget that finishes on a laptop CPU. Presets (``preset=...``):
``paper`` (600k iterations, replay 1e6) and ``pendulum`` (fast CPU sanity task).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore

VARIANTS = ("cadiff", "sac", "dmbp", "dbc", "no_bisim", "no_obs_denoise", "no_reward_denoise")


@dataclass
class EnvConfig:
    name: str = "HopperBulletEnv-v0"  # Gymnasium id (PyBullet ids included)
    pomdp: str | None = "P"  # None (full obs), "P" (positions) or "V" (velocities)
    obs_noise: float = 0.5  # std of the Gaussian observation noise (raw units)
    reward_noise: float = 0.5  # std of the Gaussian reward noise (raw units)
    norm_frames: int = 1000  # random frames used to fit observation/reward normalisation


@dataclass
class CollectorConfig:
    total_frames: int = 30_000  # env frames of the whole run
    init_random_frames: int = 5_000  # warm-up frames with uniform random actions
    frames_per_batch: int = 250  # frames collected between two rounds of updates
    num_workers: int = 1  # > 1: MultiSyncCollector over that many processes
    distributed: bool = False  # collect with torchrl's DistributedCollector (see README)
    distributed_launcher: str = "mp"  # "mp" (one machine) or "submitit" (SLURM)


@dataclass
class BufferConfig:
    size: int = 1_000_000  # replay capacity (paper: 1e6)
    batch_size: int = 64  # paper: 64
    memmap: bool = False  # memory-mapped storage (for 1e6 transitions on small RAM)
    scratch_dir: str | None = None  # where the memmap lives (None: a temp dir)


@dataclass
class NetworkConfig:
    hidden: int = 256  # width of the 2-layer actor and critic MLPs
    encoder_hidden: int = 64  # GRU width of the encoder zeta
    latent_dim: int = 16  # size of the causal state s_tilde / s_hat
    history: int = 16  # encoder window H (docs/encoder.md: velocity R² 0.95 at noise 0.5)


@dataclass
class ADMConfig:
    num_steps: int = 500  # diffusion steps K (paper: 500, linear schedule)
    delta: Any = 2  # noise intensity (int) or "auto" (paper: 2)
    sampling_steps: int = 2  # DDIM steps on the acting/update path
    network: str = "mlp"  # "mlp" or "unet" score network
    hidden: int = 64  # score network width (docs/diffusion.md: best quality per FLOP)


@dataclass
class BisimConfig:
    c_r: float = 0.5  # weight of the reward Wasserstein term
    c_s: float = 0.495  # weight of the state term (>= gamma for the value bound if set so)
    num_samples: int = 1  # M samples per distribution
    weight: float = 1.0  # multiplier of the bisimulation losses in the zeta objective


@dataclass
class OptimConfig:
    lr: float = 3e-4  # policy, value, entropy, ADM and bisimulation (paper: all 3e-4)
    gamma: float = 0.99
    tau: float = 0.005  # target soft-update rate
    target_entropy: Any = "auto"  # "auto" (-action_dim) or a float (paper prints 0.2)
    utd_ratio: float = 1.0  # gradient updates per collected frame
    max_grad_norm: float = 10.0


@dataclass
class EvalConfig:
    every_frames: int = 5_000  # evaluate every N frames
    episodes: int = 5  # episodes averaged per evaluation
    max_steps: int = 1_000  # step cap of an evaluation episode
    seed_offset: int = 10_000  # eval env seed = seed + offset (its own noise)


@dataclass
class LoggerConfig:
    backend: str = "csv"  # "csv", "tensorboard" or "wandb"
    log_dir: str = "runs"  # root of the experiment folders
    exp_name: str | None = None  # None: <variant>_<env>_<seed>
    progress_bar: bool = True


@dataclass
class CheckpointConfig:
    every_frames: int = 10_000  # 0 disables periodic checkpoints
    save_buffer: bool = True  # include the replay buffer (resume is exact only with it)


@dataclass
class Config:
    variant: str = "cadiff"  # one of VARIANTS
    seed: int = 0
    device: str = "cpu"  # "cpu" or "cuda"
    compile: bool = False  # torch.compile the update
    threads: int = 1  # torch intra-op threads (1 is fastest for these small nets on CPU)
    resume: str | None = None  # path of a checkpoint to continue from
    stop_after_frames: int | None = None  # stop (with a checkpoint) at this frame count
    env: EnvConfig = field(default_factory=EnvConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    adm: ADMConfig = field(default_factory=ADMConfig)
    bisim: BisimConfig = field(default_factory=BisimConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    # hydra: the preset group (package _global_) is merged over these defaults
    defaults: list[Any] = field(default_factory=lambda: ["_self_", {"preset": "default"}])


#: Presets: overrides on top of Config (``preset=<name>``).
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {
        "collector": {"total_frames": 600_000, "init_random_frames": 10_000},
        "buffer": {"size": 1_000_000, "memmap": True},
        "eval": {"every_frames": 20_000, "episodes": 10},
        "checkpoint": {"every_frames": 50_000},
    },
    "pendulum": {
        "env": {"name": "Pendulum-v1", "pomdp": "P", "obs_noise": 0.1, "reward_noise": 0.1},
        "collector": {"total_frames": 15_000, "init_random_frames": 1_000, "frames_per_batch": 200},
        "buffer": {"size": 100_000, "batch_size": 256},
        "network": {"history": 8},  # velocity R² 0.99 at noise 0.1 (docs/encoder.md)
        "eval": {"every_frames": 3_000, "episodes": 5, "max_steps": 200},
        "checkpoint": {"every_frames": 5_000},
    },
}


def register_configs() -> None:
    """Registers ``Config`` as hydra's primary ``config`` and the ``preset`` group."""
    cs = ConfigStore.instance()
    cs.store(name="config", node=Config)
    for name, overrides in PRESETS.items():
        cs.store(group="preset", name=name, node=overrides, package="_global_")


class ConfigError(ValueError):
    """A config field is invalid; the message names the field."""


def _require(ok: bool, field_name: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{field_name}: {message}")


def validate(cfg: Any) -> None:
    """Fails before training starts, naming the offending field."""
    from cadiff_torchrl import POMDP_PRESETS

    _require(cfg.variant in VARIANTS, "variant", f"expected one of {VARIANTS}, got {cfg.variant!r}")
    _require(
        cfg.device in ("cpu", "cuda") or str(cfg.device).startswith("cuda:"),
        "device",
        f"expected 'cpu' or 'cuda', got {cfg.device!r}",
    )
    _require(
        cfg.env.pomdp in (None, "P", "V"),
        "env.pomdp",
        f"expected null, 'P' or 'V', got {cfg.env.pomdp!r}",
    )
    if cfg.env.pomdp is not None:
        _require(
            cfg.env.name in POMDP_PRESETS,
            "env.name",
            f"{cfg.env.name!r} has no POMDP preset; supported: {sorted(POMDP_PRESETS)}",
        )
    for name in ("obs_noise", "reward_noise"):
        _require(float(cfg.env[name]) >= 0, f"env.{name}", f"must be >= 0, got {cfg.env[name]}")
    col = cfg.collector
    for name in ("total_frames", "frames_per_batch", "num_workers"):
        _require(int(col[name]) > 0, f"collector.{name}", f"must be > 0, got {col[name]}")
    _require(
        int(col.init_random_frames) >= 0,
        "collector.init_random_frames",
        f"must be >= 0, got {col.init_random_frames}",
    )
    _require(
        col.distributed_launcher in ("mp", "submitit"),
        "collector.distributed_launcher",
        f"expected 'mp' or 'submitit', got {col.distributed_launcher!r}",
    )
    _require(
        int(cfg.buffer.batch_size) > 0,
        "buffer.batch_size",
        f"must be > 0, got {cfg.buffer.batch_size}",
    )
    _require(
        int(cfg.buffer.batch_size) <= int(cfg.buffer.size),
        "buffer.batch_size",
        f"{cfg.buffer.batch_size} is larger than buffer.size={cfg.buffer.size}",
    )
    _require(
        int(cfg.buffer.batch_size) <= max(int(col.init_random_frames), int(col.frames_per_batch)),
        "buffer.batch_size",
        f"{cfg.buffer.batch_size} exceeds the frames available at the first update "
        f"(max(init_random_frames, frames_per_batch)="
        f"{max(col.init_random_frames, col.frames_per_batch)})",
    )
    delta = cfg.adm.delta
    _require(
        delta == "auto" or (isinstance(delta, int) and 0 <= delta <= cfg.adm.num_steps),
        "adm.delta",
        f"expected 'auto' or an int in [0, adm.num_steps={cfg.adm.num_steps}], got {delta!r}",
    )
    _require(
        cfg.adm.network in ("mlp", "unet"),
        "adm.network",
        f"expected 'mlp' or 'unet', got {cfg.adm.network!r}",
    )
    _require(
        0 < cfg.bisim.c_r < 1 and 0 < cfg.bisim.c_s < 1 and cfg.bisim.c_r + cfg.bisim.c_s < 1,
        "bisim.c_r/c_s",
        f"need c_r, c_s in (0, 1) with c_r + c_s < 1, got {cfg.bisim.c_r}, {cfg.bisim.c_s}",
    )
    _require(int(cfg.threads) >= 1, "threads", f"must be >= 1, got {cfg.threads}")
    every, fpb = int(cfg.checkpoint.every_frames), int(col.frames_per_batch)
    _require(
        every >= 0 and every % fpb == 0,
        "checkpoint.every_frames",
        f"must be 0 or a multiple of collector.frames_per_batch={fpb}, got {every}",
    )
    _require(
        float(cfg.optim.utd_ratio) > 0, "optim.utd_ratio", f"must be > 0, got {cfg.optim.utd_ratio}"
    )
    _require(
        int(cfg.eval.every_frames) > 0 and int(cfg.eval.episodes) > 0,
        "eval.every_frames/episodes",
        "must be > 0",
    )
    _require(
        cfg.logger.backend in ("csv", "tensorboard", "wandb"),
        "logger.backend",
        f"expected 'csv', 'tensorboard' or 'wandb', got {cfg.logger.backend!r}",
    )
