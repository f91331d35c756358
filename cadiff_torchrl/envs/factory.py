"""``make_env``: a Gymnasium/PyBullet task as a perturbed POMDP (docs/method.md §1)."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import torch
from gymnasium.error import DependencyNotInstalled
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    ObservationNorm,
    ParallelEnv,
    RewardScaling,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int
from cadiff_torchrl.envs.kernels import as_noise_scale, check_noise_width
from cadiff_torchrl.envs.perturbation import Perturbation
from cadiff_torchrl.envs.pomdp import pomdp_indices
from cadiff_torchrl.envs.seeding import PerturbedEnv, derive_seed, seed_transforms
from cadiff_torchrl.envs.suites import import_suite, resolve_task

_POMDP_KINDS = (None, "P", "V")


#: Stream tag of the noise seeded at construction (``make_env(seed=s)``), apart from the
#: noise that ``env.set_seed(s)`` seeds: a training env reseeded with ``set_seed(s)`` never
#: replays the noise of an evaluation env built with ``seed=s`` and never reseeded.
_BUILD_STREAM = 1


def worker_seeds(seed: int, num_envs: int) -> list[int]:
    """The seeds TorchRL's ``ParallelEnv.set_seed(seed)`` gives its workers, in order:
    ``make_env(num_envs=N, seed=s)`` builds worker ``i`` with the ``i``-th of them. TorchRL's
    chain: the next seed is 8 bytes of ``numpy.random.default_rng(seed)`` modulo 2**32 - 1
    (a test checks it against TorchRL's own)."""
    seeds = [seed]
    for _ in range(num_envs - 1):
        rng = np.random.default_rng(seeds[-1])
        seeds.append(int.from_bytes(rng.bytes(8), "big") % (2**32 - 1))
    return seeds


def _check_args(pomdp: str | None, reward_noise: torch.Tensor, num_envs: int) -> None:
    if pomdp not in _POMDP_KINDS:
        raise ValueError(f"pomdp must be one of {_POMDP_KINDS}, got {pomdp!r}")
    if reward_noise.numel() != 1:
        raise ValueError(f"reward_noise must be a scalar, got {reward_noise.tolist()}")
    check_int("num_envs", num_envs)


def _normalisation(value) -> tuple[torch.Tensor, torch.Tensor, float]:
    """``(obs_loc, obs_scale, reward_scale)`` as float32 vectors and a float, checked."""
    try:
        obs_loc, obs_scale, reward_scale = value
    except (TypeError, ValueError):
        raise ValueError(
            f"normalisation must be (obs_loc, obs_scale, reward_scale), got {value!r}"
        ) from None
    loc = torch.as_tensor(obs_loc, dtype=torch.float32).reshape(-1)
    scale = torch.as_tensor(obs_scale, dtype=torch.float32).reshape(-1)
    if loc.shape != scale.shape or not bool((scale > 0).all()):
        raise ValueError(
            "normalisation: obs_loc and obs_scale must have one value per observation "
            f"dimension and obs_scale > 0, got {loc.tolist()} and {scale.tolist()}"
        )
    if not float(reward_scale) > 0:
        raise ValueError(f"normalisation: reward_scale must be > 0, got {reward_scale!r}")
    return loc, scale, float(reward_scale)


def _make_single_env(
    env_id: str,
    *,
    pomdp: str | None,
    obs_noise: torch.Tensor,
    reward_noise: torch.Tensor,
    seed: int | None,
    clean_copies: bool,
    device: str,
    normalisation: tuple[torch.Tensor, torch.Tensor, float] | None,
) -> PerturbedEnv:
    import_suite(env_id)  # here, so that spawned worker processes see the registrations
    try:
        base = GymEnv(env_id, device=device)
    except DependencyNotInstalled as error:  # e.g. the MuJoCo tasks without mujoco
        raise ImportError(
            f"{env_id} needs an optional dependency ({error}); for Gymnasium's MuJoCo tasks: "
            'pip install -e ".[mujoco]"'
        ) from error
    perturbation = Perturbation.pomdp(
        env_id, pomdp, obs_std=obs_noise, reward_std=reward_noise, clean_copies=clean_copies
    )
    width = (
        len(perturbation.keep)
        if perturbation.keep
        else base.observation_spec[keys.OBSERVATION].shape[-1]
    )
    check_noise_width("obs_noise", obs_noise, width, "the (masked) observation")
    reward_keys = [keys.REWARD, keys.REWARD_CLEAN] if clean_copies else [keys.REWARD]
    transforms = [DoubleToFloat(), perturbation, RewardSum(in_keys=reward_keys), StepCounter()]
    env = PerturbedEnv(base, Compose(*transforms))
    # reading the spec checks the mask against the env now, not mid-run
    obs_dim = env.observation_spec[keys.OBSERVATION].shape[-1]
    # what the agent reads, appended to the same Compose
    if normalisation is not None:
        loc, scale, reward_scale = normalisation
        if loc.numel() != obs_dim:
            raise ValueError(
                f"normalisation: {loc.numel()} obs_loc/obs_scale values for an observation "
                f"of width {obs_dim} (after masking)"
            )
        obs_keys = [keys.OBSERVATION] + ([keys.OBSERVATION_CLEAN] if clean_copies else [])
        env.append_transform(
            ObservationNorm(loc=loc, scale=scale, in_keys=obs_keys, standard_normal=True)
        )
        env.append_transform(RewardScaling(loc=0.0, scale=reward_scale, standard_normal=True))
    if seed is not None:  # the physics, and the noise on its own stream (None: fresh entropy)
        TransformedEnv.set_seed(env, seed)
        seed_transforms(env, derive_seed(seed, _BUILD_STREAM))
    return env


def make_env(
    env_id: str,
    *,
    pomdp: str | None = None,
    obs_noise: float | Sequence[float] | torch.Tensor = 0.0,
    reward_noise: float = 0.0,
    seed: int | None = None,
    num_envs: int = 1,
    clean_copies: bool = True,
    device: str = "cpu",
    normalisation: tuple[Sequence[float], Sequence[float], float] | None = None,
    mp_start_method: str | None = None,
) -> EnvBase:
    """Builds ``env_id`` as a P²OMDP: the task, its perturbation and its normalisation.

    GymEnv -> float32 -> :class:`Perturbation` (mask -> clean copies -> noise) -> ``RewardSum``
    (``episode_reward`` and, with clean copies, ``episode_reward_clean``, in raw units) ->
    ``StepCounter`` -> [normalisation], in one ``Compose``.

    The agent adds what its policy reads (a history window, a carried encoder state, the
    carried ADM guidance): ``env.append_transform(t)`` for each of
    :meth:`CaDiffFrontEnd.env_transforms(action_dim)
    <cadiff_torchrl.frontend.CaDiffFrontEnd.env_transforms>` (with ``num_envs > 1``:
    ``TransformedEnv(env, Compose(*transforms))`` around the ``ParallelEnv``).

    Args:
        env_id: a Gymnasium id: PyBullet's (``"HopperBulletEnv-v0"``), pomdp-baselines'
            (``"HopperBLT-P-v0"``: the PyBullet task with its mask; ``pomdp`` None or the
            same), POPGym's (``"popgym-PositionOnlyPendulumEasy-v0"``, extra ``popgym``:
            the suite masks by itself) or any registered one (:mod:`~cadiff_torchrl.envs.suites`).
        pomdp: ``None`` (full observation), ``"P"`` (positions) or ``"V"`` (velocities).
        obs_noise: std of the Gaussian observation noise in raw units, a scalar or one value
            per kept observation dimension.
        reward_noise: std of the Gaussian reward noise.
        seed: seeds the base env and the noise: the same seed gives the same perturbed
            trajectory. The returned env is a :class:`PerturbedEnv`, whose ``set_seed(s)``
            seeds physics and noise too, the noise on another stream than ``seed=s`` at
            construction (so a reseeded training env never replays an evaluation env built
            with the same seed). ``None`` draws fresh randomness.
        num_envs: ``> 1`` gives a ``ParallelEnv`` whose workers draw independent noise:
            worker ``i`` is seeded as TorchRL's ``ParallelEnv.set_seed(seed)`` seeds it.
        clean_copies: keep ``"observation_clean"`` / ``("next", "reward_clean")`` for evaluation.
        device: device of the env's tensors.
        normalisation: ``(obs_loc, obs_scale, reward_scale)``: ``ObservationNorm`` on the
            observation (and its clean copy, so evaluation compares like with like) and
            ``RewardScaling`` of the reward, both to standard-normal units.
        mp_start_method: the ``ParallelEnv``'s start method with ``num_envs > 1``
            (``"fork"``, ``"spawn"``; ``None``: TorchRL's default).

    Examples:
        >>> env = make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=0)
        >>> env.observation_spec["observation"].shape
        torch.Size([2])
    """
    obs_std = as_noise_scale(obs_noise, "obs_noise")
    reward_std = as_noise_scale(reward_noise, "reward_noise")
    env_id, pomdp = resolve_task(env_id, pomdp)
    _check_args(pomdp, reward_std, num_envs)
    if pomdp is not None:
        pomdp_indices(env_id, pomdp)  # fail fast on an env without a preset
    norm = None if normalisation is None else _normalisation(normalisation)
    factory = functools.partial(
        _make_single_env,
        env_id,
        pomdp=pomdp,
        obs_noise=obs_std,
        reward_noise=reward_std,
        clean_copies=clean_copies,
        device=device,
        normalisation=norm,
    )
    if num_envs == 1:
        return factory(seed=seed)
    seeds = worker_seeds(seed, num_envs) if seed is not None else [None] * num_envs
    workers = [functools.partial(factory, seed=s) for s in seeds]
    return ParallelEnv(num_envs, workers, device=device, mp_start_method=mp_start_method)
