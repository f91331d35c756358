"""Shared builders of the recipe: envs, normalisation, collector, replay buffer, optimiser, logger.

Every variant goes through these; baselines and ablations differ only in the
:class:`recipes.agent.Agent` they build (``recipes/variants.py``).
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.record.loggers import Logger, get_logger

from cadiff_torchrl import derive_seed, keys, make_env


@dataclass(frozen=True)
class EnvStats:
    """What the recipe reads from the task once, on random-policy frames: the running
    normalisation (docs/method.md §2) and the action bounds. Stored in checkpoints, so a
    resumed run normalises exactly as the original and nothing builds an env to read sizes."""

    obs_loc: tuple[float, ...]
    obs_scale: tuple[float, ...]
    reward_scale: float
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

    @property
    def obs_dim(self) -> int:
        return len(self.obs_loc)

    @property
    def action_dim(self) -> int:
        return len(self.action_low)


def _perturbed_env(cfg, seed: int, **kwargs) -> EnvBase:
    """``make_env`` with the task and perturbation of ``cfg.env``."""
    return make_env(
        cfg.env.name,
        pomdp=cfg.env.pomdp,
        obs_noise=cfg.env.obs_noise,
        reward_noise=cfg.env.reward_noise,
        seed=seed,
        **kwargs,
    )


def fit_env_stats(cfg, seed: int) -> EnvStats:
    """Observation mean/std and reward std of ``cfg.env.norm_frames`` random (perturbed)
    frames, and the action bounds."""
    env = _perturbed_env(cfg, seed, clean_copies=False)
    td = env.rollout(cfg.env.norm_frames, break_when_any_done=False)
    space = env.action_spec.space
    env.close()
    obs = td.get(keys.OBSERVATION).double()
    reward_std = float(td.get((keys.NEXT, keys.REWARD)).double().std().clamp_min(1e-3))
    return EnvStats(
        obs_loc=tuple(obs.mean(0).tolist()),
        obs_scale=tuple(obs.std(0).clamp_min(1e-3).tolist()),
        reward_scale=reward_std,
        action_low=tuple(space.low.reshape(-1).tolist()),
        action_high=tuple(space.high.reshape(-1).tolist()),
    )


def build_env(cfg, stats: EnvStats, agent_transforms: Sequence[Transform], *, seed: int) -> EnvBase:
    """The perturbed POMDP of ``cfg.env`` (``make_env``'s one transform stack, normalised by
    ``stats``) with the transforms the agent's policy reads appended (copies of
    ``agent_transforms``: ``Agent.env_transforms()``, the encoder's input and theta's carried
    guidance). The clean copies are kept and normalised too (evaluation only; no training
    code reads them, docs/method.md §1)."""
    env = _perturbed_env(
        cfg,
        seed,
        device=cfg.device,
        normalisation=(stats.obs_loc, stats.obs_scale, stats.reward_scale),
    )
    for transform in agent_transforms:
        env.append_transform(copy.deepcopy(transform))
    return env


_SEED_PURPOSES = {"normalisation": 1, "segment": 2, "eval": 3, "worker": 4}


def purpose_seed(seed: int, purpose: str, index: int = 0) -> int:
    """The env seed of one ``purpose`` and ``index`` of run ``seed`` (31 bits): the library's
    ``derive_seed(seed, purpose id, index)``, so that no two (seed, purpose, index) collide
    the way offsets do (an evaluation never reuses a training segment's env seed)."""
    return derive_seed(seed, _SEED_PURPOSES[purpose], index, bits=31)


def env_factory(cfg, stats: EnvStats, agent_transforms: Sequence[Transform], seed: int):
    """A picklable zero-argument factory (collector workers build their own env)."""
    return functools.partial(build_env, cfg, stats, list(agent_transforms), seed=seed)


def build_collector(cfg, make_factory, policy, *, seed: int, frames: int, init_random_frames: int):
    """Collector for ``frames`` frames; ``make_factory(seed)`` gives one env factory.

    ``collector.num_workers > 1``: a ``MultiSyncCollector`` (or TorchRL's
    ``DistributedCollector`` with ``collector.distributed``) whose workers get
    independent env seeds (``purpose_seed(seed, "worker", i)``), hence independent noise.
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
        make_factory(purpose_seed(seed, "worker", i)) for i in range(cfg.collector.num_workers)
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


def build_logger(cfg, exp_name: str, log_dir: str) -> Logger:
    logger = get_logger(cfg.logger.backend, logger_name=log_dir, experiment_name=exp_name)
    assert logger is not None
    return logger


def seed_everything(seed: int) -> None:
    """The one place randomness is seeded (library code takes generators)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
