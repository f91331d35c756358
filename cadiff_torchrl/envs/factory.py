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
    InitTracker,
    ObservationNorm,
    ParallelEnv,
    RewardScaling,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_positive_int
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.envs.history import HistoryWindow
from cadiff_torchrl.envs.perturbation import Perturbation
from cadiff_torchrl.envs.seeding import PerturbedEnv, derive_seed, seed_transforms
from cadiff_torchrl.envs.transforms import ObservationMask, as_noise_scale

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
    check_positive_int("num_envs", num_envs)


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
    history: int | None,
    recurrent_state: int | None,
    guidance_dim: int | None,
) -> PerturbedEnv:
    # Imported here so that spawned worker processes see the PyBullet registrations.
    import pybullet_envs_gymnasium  # noqa: F401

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
    if obs_noise.numel() > 1 and obs_noise.numel() != width:
        raise ValueError(
            f"obs_noise has {obs_noise.numel()} entries but the (masked) observation has last "
            f"dimension {width}; pass a scalar or one value per kept dimension"
        )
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
    if history is not None:
        env.append_transform(HistoryWindow(history=history))
    if recurrent_state is not None:
        env.append_transform(InitTracker(init_key=keys.IS_INIT))
        env.append_transform(
            CarryForward(keys.RECURRENT_STATE_OUT, keys.RECURRENT_STATE, shape=(recurrent_state,))
        )
    if guidance_dim is not None or recurrent_state is not None:
        action_dim = base.action_spec.shape[-1]
        env.append_transform(CarryForward(keys.ACTION, keys.PREV_ACTION, shape=(action_dim,)))
    if guidance_dim is not None:
        env.append_transform(
            CarryForward(keys.STATE_DENOISED, keys.PREV_STATE_DENOISED, shape=(guidance_dim,))
        )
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
    history: int | None = None,
    recurrent_state: int | None = None,
    guidance_dim: int | None = None,
    mp_start_method: str | None = None,
) -> EnvBase:
    """Builds ``env_id`` as a P²OMDP with every transform the agent reads, in one place.

    GymEnv -> float32 -> :class:`Perturbation` (mask -> clean copies -> noise) -> ``RewardSum``
    (``episode_reward`` and, with clean copies, ``episode_reward_clean``, in raw units) ->
    ``StepCounter`` -> [normalisation] -> [history window] -> [``InitTracker`` and the carried
    encoder state] -> [carried previous action] -> [carried ADM guidance].

    Args:
        env_id: a Gymnasium id (PyBullet ids such as ``"HopperBulletEnv-v0"`` included).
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
        history: window length ``H``: appends a :class:`HistoryWindow` (the encoder's input).
        recurrent_state: hidden width of a recurrent encoder
            (:func:`~cadiff_torchrl.modules.recurrent_encoder.make_recurrent_encoder`):
            appends TorchRL's ``InitTracker`` (``is_init``) and a :class:`CarryForward` of its
            state ``encoder_state_out`` -> ``encoder_state`` (zeros at reset), and the
            carried ``prev_action`` it reads.
        guidance_dim: width of the denoised state ``s_hat``: appends :class:`CarryForward`
            transforms that write the ADM guidance ``prev_state_denoised`` and
            ``prev_action`` into every step.
        mp_start_method: the ``ParallelEnv``'s start method with ``num_envs > 1``
            (``"fork"``, ``"spawn"``; ``None``: TorchRL's default).

    Examples:
        >>> env = make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=0)
        >>> env.observation_spec["observation"].shape
        torch.Size([2])
    """
    obs_std = as_noise_scale(obs_noise, "obs_noise")
    reward_std = as_noise_scale(reward_noise, "reward_noise")
    _check_args(pomdp, reward_std, num_envs)
    if pomdp is not None:
        ObservationMask.pomdp(env_id, pomdp)  # fail fast on an env without a preset
    for name, value in (("guidance_dim", guidance_dim), ("recurrent_state", recurrent_state)):
        if value is not None:
            check_positive_int(name, value)
    if history is not None and recurrent_state is not None:
        raise ValueError("history (window encoder) and recurrent_state are exclusive, got both")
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
        history=history,
        recurrent_state=recurrent_state,
        guidance_dim=guidance_dim,
    )
    if num_envs == 1:
        return factory(seed=seed)
    seeds = worker_seeds(seed, num_envs) if seed is not None else [None] * num_envs
    workers = [functools.partial(factory, seed=s) for s in seeds]
    return ParallelEnv(num_envs, workers, device=device, mp_start_method=mp_start_method)
