"""Shared builders of the recipe: envs, normalisation, collector, replay buffer, optimiser, logger.

Every variant goes through these; baselines and ablations differ only in the
:class:`recipes.agent.Agent` they build (``recipes/variants.py``).
"""

from __future__ import annotations

import functools
import tempfile
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ObservationNorm, RewardScaling, TransformedEnv
from torchrl.record.loggers import Logger, get_logger

from cadiff_torchrl import CarryForward, encoder_transforms, keys, make_env
from recipes.variants import components


@dataclass(frozen=True)
class Normalisation:
    """Running-normalisation statistics fitted once on random-policy frames (docs/method.md §2)."""

    obs_loc: tuple[float, ...]
    obs_scale: tuple[float, ...]
    reward_scale: float


def _perturbed_env(cfg, seed: int, **kwargs) -> TransformedEnv:
    """``make_env`` with the task and perturbation of ``cfg.env``."""
    env = make_env(
        cfg.env.name,
        pomdp=cfg.env.pomdp,
        obs_noise=cfg.env.obs_noise,
        reward_noise=cfg.env.reward_noise,
        seed=seed,
        **kwargs,
    )
    assert isinstance(env, TransformedEnv)
    return env


def fit_normalisation(cfg, seed: int) -> Normalisation:
    """Observation mean/std and reward std of ``cfg.env.norm_frames`` random (perturbed) frames."""
    env = _perturbed_env(cfg, seed, clean_copies=False)
    td = env.rollout(cfg.env.norm_frames, break_when_any_done=False)
    env.close()
    obs = td.get(keys.OBSERVATION).double()
    reward_std = float(td.get((keys.NEXT, keys.REWARD)).double().std().clamp_min(1e-3))
    return Normalisation(
        obs_loc=tuple(obs.mean(0).tolist()),
        obs_scale=tuple(obs.std(0).clamp_min(1e-3).tolist()),
        reward_scale=reward_std,
    )


def build_env(cfg, norm: Normalisation, *, seed: int, state_dim: int, action_dim: int) -> EnvBase:
    """The perturbed POMDP of ``cfg.env`` plus what the variant's policy reads.

    make_env -> observation/reward normalisation -> [history window] -> [carried guidance].
    The clean observation copy is normalised too, so that evaluation diagnostics compare
    like with like (no training code reads it, docs/method.md §1).
    """
    parts = components(cfg.variant, cfg.bisim.form)
    env = _perturbed_env(cfg, seed, device=cfg.device)
    env.append_transform(
        ObservationNorm(
            loc=torch.tensor(norm.obs_loc, dtype=torch.float32),
            scale=torch.tensor(norm.obs_scale, dtype=torch.float32),
            in_keys=[keys.OBSERVATION, keys.OBSERVATION_CLEAN],
            standard_normal=True,
        )
    )
    env.append_transform(RewardScaling(loc=0.0, scale=norm.reward_scale, standard_normal=True))
    if parts.encoder:
        env = encoder_transforms(env, history=cfg.network.history)
    if parts.theta is not None:
        env.append_transform(CarryForward(keys.ACTION, keys.PREV_ACTION, shape=(action_dim,)))
        env.append_transform(CarryForward(keys.STATE, keys.PREV_STATE, shape=(state_dim,)))
    return env


_SEED_PURPOSES = {"normalisation": 1, "segment": 2, "eval": 3, "worker": 4}


def derive_seed(seed: int, purpose: str, index: int = 0) -> int:
    """An independent 31-bit seed for one ``purpose`` and ``index`` of run ``seed``.

    ``SeedSequence`` mixing: no two (seed, purpose, index) collide the way offsets do
    (e.g. an evaluation never reuses a training segment's env seed).
    """
    mixed = np.random.SeedSequence([seed, _SEED_PURPOSES[purpose], index]).generate_state(1)
    return int(mixed[0]) & 0x7FFFFFFF


def default_exp_name(cfg) -> str:
    """The run folder: ``<variant>[_<form>][_z<zeta_grad>]_<env>_<pomdp>_n<noise>`` then
    ``_r<reward noise>_d<delta>_s<seed>`` (form and zeta_grad only where not the defaults).

    Noise, delta, a non-default bisimulation form and ``zeta_grad`` are in the name so that
    sweeps over them don't collide.
    """
    env = cfg.env
    tags = "".join(
        [
            f"_{cfg.bisim.form}" if cfg.bisim.form != "paper" else "",
            f"_z{cfg.zeta_grad}" if cfg.zeta_grad != "both" else "",
        ]
    )
    return (
        f"{cfg.variant}{tags}_{env.name}_{env.pomdp}_n{env.obs_noise}_r{env.reward_noise}"
        f"_d{cfg.adm.delta}_s{cfg.seed}"
    )


def env_factory(cfg, norm: Normalisation, *, seed: int, state_dim: int, action_dim: int):
    """A picklable zero-argument factory (collector workers build their own env)."""
    return functools.partial(
        build_env, cfg, norm, seed=seed, state_dim=state_dim, action_dim=action_dim
    )


def build_collector(cfg, make_factory, policy, *, seed: int, frames: int, init_random_frames: int):
    """Collector for ``frames`` frames; ``make_factory(seed)`` gives one env factory.

    ``collector.num_workers > 1``: a ``MultiSyncCollector`` (or TorchRL's
    ``DistributedCollector`` with ``collector.distributed``) whose workers get
    independent env seeds (``derive_seed(seed, "worker", i)``), hence independent noise.
    """
    if cfg.collector.num_workers == 1 and not cfg.collector.distributed:
        return Collector(
            make_factory(seed),
            policy=policy,
            frames_per_batch=cfg.collector.frames_per_batch,
            total_frames=frames,
            init_random_frames=init_random_frames,
            device=cfg.device,
            auto_register_policy_transforms=False,
        )
    factories = [
        make_factory(derive_seed(seed, "worker", i)) for i in range(cfg.collector.num_workers)
    ]
    common = dict(
        policy=policy,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=frames,
        init_random_frames=init_random_frames,
        device=cfg.device,
    )
    if cfg.collector.distributed:
        from torchrl.collectors.distributed import DistributedCollector

        return DistributedCollector(
            factories, launcher=cfg.collector.distributed_launcher, sync=True, **common
        )
    collector = MultiSyncCollector(factories, **common)
    collector.set_seed(seed)  # the workers' own torch RNGs (warm-up and exploration)
    return collector


def build_replay_buffer(cfg) -> TensorDictReplayBuffer:
    """Uniform replay (``LazyTensorStorage``, or memory-mapped with ``buffer.memmap``)."""
    if cfg.buffer.memmap:
        scratch = cfg.buffer.scratch_dir or tempfile.mkdtemp(prefix="cadiff_rb_")
        storage = LazyMemmapStorage(cfg.buffer.size, scratch_dir=scratch)
    else:
        storage = LazyTensorStorage(cfg.buffer.size)
    return TensorDictReplayBuffer(storage=storage, batch_size=cfg.buffer.batch_size)


#: Entries written by the acting policy that the update recomputes: not stored.
EPHEMERAL_KEYS = (keys.STATE, keys.STATE_NOISY, "loc", "scale", "collector")


def storable(data: TensorDictBase) -> TensorDictBase:
    """Flatten a collector batch to transitions; drop what the update recomputes and the
    clean copies (evaluation only: no training code may read them, docs/method.md §1)."""
    data = data.reshape(-1)
    clean = [k for k in data.keys(True, True) if keys.is_clean_key(k)]
    return data.exclude(*EPHEMERAL_KEYS, *[(keys.NEXT, k) for k in EPHEMERAL_KEYS], *clean)


def build_optimizer(agent, lr: float) -> torch.optim.Optimizer:
    """One Adam over every trainable group (all learning rates are 3e-4 in the paper)."""
    seen: set[int] = set()
    groups = []
    for name, params in agent.module_groups().items():
        unique = [p for p in params if id(p) not in seen and p.requires_grad]
        seen.update(id(p) for p in unique)
        if unique:
            groups.append({"params": unique, "lr": lr, "name": name})
    return torch.optim.Adam(groups, foreach=True)


def build_logger(cfg, exp_name: str, log_dir: str) -> Logger:
    logger = get_logger(cfg.logger.backend, logger_name=log_dir, experiment_name=exp_name)
    assert logger is not None
    return logger


def seed_everything(seed: int) -> None:
    """The one place randomness is seeded (library code takes generators)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
