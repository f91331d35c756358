"""Shared builders of the recipe: envs, normalisation, collector, replay buffer, optimiser, logger.

Every variant goes through these; baselines and ablations differ only in the
:class:`recipes.agent.Agent` they build (``recipes/variants.py``).
"""

from __future__ import annotations

import copy
import functools
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Bounded, LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.record.loggers import Logger, get_logger

from cadiff_torchrl import keys, make_env
from cadiff_torchrl.envs.seeding import derive_seed
from cadiff_torchrl.envs.suites import default_mask
from cadiff_torchrl.replay import BlockSampler
from recipes.config import BufferConfig
from recipes.variants import Components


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

    def action_spec(self, device: str = "cpu") -> Bounded:
        return Bounded(
            low=torch.tensor(self.action_low),
            high=torch.tensor(self.action_high),
            shape=(self.action_dim,),
            device=device,
        )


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


#: The recipe's default replayed blocks: (burn-in, trained rows).
_DEFAULT_BLOCKS = (BufferConfig.burn_in, BufferConfig.block_targets)


def default_exp_name(cfg) -> str:
    """The run folder: ``<variant>[_<algo>][_<form>][_z<zeta_grad>][_sep][_blocks<B>+<T>]``
    then ``_<env>_<pomdp>_n<noise>_r<reward noise>_d<delta>_s<seed>`` (the bracketed tags
    only where not the defaults: separate actor and critic encoders, the replayed blocks'
    burn-in and trained rows).

    Noise, delta, a non-default algo, bisimulation form, ``zeta_grad`` and the recurrent
    control's options are in the name so that sweeps over them don't collide.
    """
    env, buf = cfg.env, cfg.buffer
    pomdp = default_mask(env.name) if env.pomdp == "auto" else env.pomdp  # as validate fills it
    blocks = (buf.burn_in, buf.block_targets)
    tags = "".join(
        [
            f"_{cfg.algo}" if cfg.algo != "sac" else "",
            f"_{cfg.bisim.form}" if cfg.bisim.form != "paper" else "",
            f"_z{cfg.zeta_grad}" if cfg.zeta_grad != "both" else "",
            "_sep" if cfg.network.separate_encoders else "",
            f"_blocks{blocks[0]}+{blocks[1]}" if blocks != _DEFAULT_BLOCKS else "",
        ]
    )
    return (
        f"{cfg.variant}{tags}_{env.name}_{pomdp}_n{env.obs_noise}_r{env.reward_noise}"
        f"_d{cfg.adm.delta}_s{cfg.seed}"
    )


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


def build_replay_buffer(cfg, parts: Components) -> TensorDictReplayBuffer:
    """Uniform replay of transitions (``LazyTensorStorage``, or memory-mapped with
    ``buffer.memmap``); with the recurrent encoder (``parts.encoder``), blocks of consecutive
    steps (``BlockSampler``) from a ``[time, stream]`` storage, ``buffer.batch_size`` trained
    rows."""
    recurrent = parts.encoder == "recurrent"
    ndim = 2 if recurrent else 1
    if cfg.buffer.memmap:
        scratch = cfg.buffer.scratch_dir or tempfile.mkdtemp(prefix="cadiff_rb_")
        storage = LazyMemmapStorage(cfg.buffer.size, scratch_dir=scratch, ndim=ndim)
    else:
        storage = LazyTensorStorage(cfg.buffer.size, ndim=ndim)
    if not recurrent:
        return TensorDictReplayBuffer(storage=storage, batch_size=cfg.buffer.batch_size)
    sampler = BlockSampler(burn_in=cfg.buffer.burn_in, targets=cfg.buffer.block_targets)
    rows = cfg.buffer.batch_size // sampler.targets * sampler.block_len
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=rows)


def sample(buffer: TensorDictReplayBuffer, batch_size: int | None = None) -> TensorDictBase:
    """One replay batch of ``batch_size`` trained transitions (default: the buffer's):
    ``[batch_size]`` transitions, or ``[blocks, block_len]`` blocks of which the last
    ``targets`` rows are trained on."""
    sampler = buffer.sampler
    if not isinstance(sampler, BlockSampler):
        return buffer.sample(batch_size)
    rows = None if batch_size is None else batch_size // sampler.targets * sampler.block_len
    return buffer.sample(rows).reshape(-1, sampler.block_len)


#: Entries written by the acting policy that the update recomputes: not stored.
EPHEMERAL_KEYS = (keys.STATE_DENOISED, keys.LATENT, keys.ACTOR_LATENT, "loc", "scale", "collector")
#: The recurrent encoders' carried states (the critic's, the actor's own)...
_STATES = (keys.RECURRENT_STATE, keys.RECURRENT_STATE_OUT, keys.ACTOR_STATE, keys.ACTOR_STATE_OUT)
#: ...at the root and under "next", and the guidance an update recomputes for "next".
_RECURRENT_EPHEMERAL = (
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
    drop = [*EPHEMERAL_KEYS, *[(keys.NEXT, k) for k in EPHEMERAL_KEYS], *clean]
    if not streams:
        return data.reshape(-1).exclude(*drop)
    data = data if data.ndim == 2 else data.reshape(1, -1)
    data = data.exclude(*drop, *_RECURRENT_EPHEMERAL)
    if keys.PREV_STATE_DENOISED in data:  # theta's guidance, O(1) values: half precision
        data.set(keys.PREV_STATE_DENOISED, data.get(keys.PREV_STATE_DENOISED).half())
    return data


def build_optimizer(agent, lr: float, beta1: float = 0.9) -> torch.optim.Optimizer:
    """One Adam over every trainable group (all learning rates are 3e-4 in the paper; CrossQ's
    preset: 1e-3 with ``beta1`` 0.5, ``recipes/algos.py``)."""
    seen: set[int] = set()
    groups = []
    for name, params in agent.module_groups().items():
        unique = [p for p in params if id(p) not in seen and p.requires_grad]
        seen.update(id(p) for p in unique)
        if unique:
            groups.append({"params": unique, "lr": lr, "name": name})
    return torch.optim.Adam(groups, foreach=True, betas=(beta1, 0.999))


def build_logger(cfg, exp_name: str, log_dir: str) -> Logger:
    logger = get_logger(cfg.logger.backend, logger_name=log_dir, experiment_name=exp_name)
    assert logger is not None
    return logger


def seed_everything(seed: int) -> None:
    """The one place randomness is seeded (library code takes generators)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
