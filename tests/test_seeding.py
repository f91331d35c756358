"""Seeding the perturbed env: ``set_seed`` reaches the noise, and workers never share a stream.

Real TorchRL classes throughout: ``ParallelEnv`` (fork and spawn), ``EnvCreator``,
``SerialEnv``. Noise is read back as ``observation - observation_clean``.
"""

from __future__ import annotations

import functools
import multiprocessing

import pytest
import torch
from torchrl.envs import (
    Compose,
    EnvCreator,
    GymEnv,
    ParallelEnv,
    TransformedEnv,
    check_env_specs,
)

from cadiff_torchrl import (
    CleanCopy,
    GaussianNoise,
    ObservationDropout,
    PerturbedEnv,
    make_env,
    seed_transforms,
)
from cadiff_torchrl.envs.seeding import RandomStream

PENDULUM = "Pendulum-v1"
START_METHODS = ["fork", pytest.param("spawn", marks=pytest.mark.slow)]


def _noise(td: torch.Tensor) -> torch.Tensor:
    return td["observation"] - td["observation_clean"]


def _rollout(env, steps: int = 10):
    torch.manual_seed(0)  # the random actions
    return env.rollout(steps, break_when_any_done=False)


def _correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])


def pendulum_p(seed: int | None = 0, **kwargs):
    return make_env(PENDULUM, pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=seed, **kwargs)


def hand_composed() -> TransformedEnv:
    """A client's env: TorchRL's own TransformedEnv around this package's transforms."""
    return TransformedEnv(GymEnv(PENDULUM), Compose(CleanCopy(), GaussianNoise(0.1)))


def test_set_seed_twice_on_one_make_env_env_gives_identical_perturbed_rollouts():
    env = pendulum_p(seed=0)
    env.set_seed(3)
    a = _rollout(env)
    env.set_seed(3)
    b = _rollout(env)
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    env.set_seed(4)
    c = _rollout(env)
    assert not torch.isin(_noise(c), _noise(a)).any()


def test_same_seed_at_construction_replays_and_set_seed_is_another_stream():
    built, again = _rollout(pendulum_p(seed=3), 200), _rollout(pendulum_p(seed=3), 200)
    assert torch.equal(built["observation"], again["observation"])  # asked to: same seed
    reseeded = pendulum_p(seed=0)
    reseeded.set_seed(3)  # a training env reseeded as TorchRL's scripts do
    noise = _noise(_rollout(reseeded, 200))
    assert abs(_correlation(noise, _noise(built))) < 0.2


def test_noise_does_not_draw_from_the_global_rng():
    env = pendulum_p(seed=0)
    state = torch.get_rng_state()
    td = env.reset()
    td["action"] = torch.zeros(1)
    td = env.step(td)
    assert torch.equal(torch.get_rng_state(), state)
    assert (_noise(td["next"]) != 0).all()


def test_hand_composed_env_seeds_its_transforms_with_seed_transforms_or_perturbed_env():
    env = hand_composed()
    env.set_seed(3)  # TorchRL's own set_seed: the physics only
    assert seed_transforms(env, 3) == 1
    a = _rollout(env)
    env.set_seed(3)
    seed_transforms(env, 3)
    assert torch.equal(_rollout(env)["observation"], a["observation"])
    wrapped = PerturbedEnv(GymEnv(PENDULUM), Compose(CleanCopy(), GaussianNoise(0.1)))
    wrapped.set_seed(3)
    assert torch.equal(_rollout(wrapped)["observation"], a["observation"])


def test_unseeded_transforms_draw_different_noise_in_two_envs():
    a, b = _rollout(hand_composed()), _rollout(hand_composed())
    assert not torch.isin(_noise(a), _noise(b)).any()


def _two_worker_noise(env, steps: int = 200) -> tuple[torch.Tensor, torch.Tensor]:
    try:
        check_env_specs(env, seed=None)
        td = _rollout(env, steps)
    finally:
        env.close()
    noise = _noise(td)
    return noise[0], noise[1]


def _assert_independent(first: torch.Tensor, second: torch.Tensor) -> None:
    # (single float32 values may collide by chance over 200 steps; whole rows may not)
    assert not (first == second).all(-1).any()
    assert abs(_correlation(first, second)) < 0.2


@pytest.mark.parametrize("start_method", START_METHODS)
@pytest.mark.parametrize("seeded", [True, False])
def test_workers_of_a_hand_composed_parallel_env_never_share_noise(start_method, seeded):
    env = ParallelEnv(2, hand_composed, mp_start_method=start_method)
    if seeded:
        env.set_seed(3)  # TorchRL seeds only the physics: the transforms stay OS-seeded
    _assert_independent(*_two_worker_noise(env))


@pytest.mark.parametrize("start_method", START_METHODS)
@pytest.mark.parametrize("seed", [0, None])
def test_make_env_workers_never_share_noise(start_method, seed):
    env = make_env(
        PENDULUM, pomdp="P", obs_noise=0.1, seed=seed, num_envs=2, mp_start_method=start_method
    )
    _assert_independent(*_two_worker_noise(env))


@pytest.mark.parametrize("start_method", START_METHODS)
def test_client_parallel_env_of_seeded_make_env_after_set_seed(start_method):
    # a client script: every worker built with the same seed, then set_seed on the batch
    env = ParallelEnv(2, EnvCreator(lambda: pendulum_p(0)), mp_start_method=start_method)
    try:
        check_env_specs(env, seed=3)
        env.set_seed(3)
        first = _rollout(env, 200)
        _assert_independent(_noise(first)[0], _noise(first)[1])
        env.set_seed(3)
        again = _rollout(env, 200)
        assert torch.equal(again["observation"], first["observation"])
        assert torch.equal(again["next", "reward"], first["next", "reward"])
    finally:
        env.close()


@pytest.mark.slow
def test_make_env_num_envs_inside_env_creator_and_an_outer_parallel_env():
    inner = functools.partial(pendulum_p, 0, num_envs=2, mp_start_method="fork")
    creator = EnvCreator(inner)  # builds it once here and shares its state dict
    env = creator()
    try:
        check_env_specs(env, seed=0)
    finally:
        env.close()
    outer = ParallelEnv(2, EnvCreator(inner), mp_start_method="fork")
    try:
        check_env_specs(outer, seed=0)
        outer.set_seed(5)
        noise = _noise(_rollout(outer, 50)).reshape(4, 50, -1)
        for i in range(4):
            for j in range(i):
                assert not torch.isin(noise[i], noise[j]).any(), (i, j)
    finally:
        outer.close()


def _dropout_env() -> TransformedEnv:
    return TransformedEnv(GymEnv(PENDULUM), ObservationDropout(0.5, mask_key="kept"))


def test_dropout_masks_differ_across_forked_workers():
    env = ParallelEnv(2, _dropout_env, mp_start_method="fork")
    try:
        td = _rollout(env, 100)
    finally:
        env.close()
    assert not torch.equal(td["kept"][0], td["kept"][1])


_INHERITED = RandomStream()


def _draw_from_the_inherited_stream(_: int) -> list[float]:
    return torch.randn(8, generator=_INHERITED.generator).tolist()


def test_an_unseeded_stream_inherited_by_forked_processes_is_reseeded_in_each():
    parent_state = _INHERITED.generator.get_state()  # drawn here, before the fork
    with multiprocessing.get_context("fork").Pool(2) as pool:
        first, second = pool.map(_draw_from_the_inherited_stream, [0, 1])
    _INHERITED.generator.set_state(parent_state)
    parent = torch.randn(8, generator=_INHERITED.generator).tolist()
    assert first != parent and second != parent and first != second


def test_a_seeded_stream_is_the_same_in_every_process():
    stream = RandomStream()
    stream.set_seed(7)
    a = torch.randn(4, generator=stream.generator)
    stream.set_seed(7)
    assert torch.equal(torch.randn(4, generator=stream.generator), a)


def test_torchrl_script_pattern_train_reseeded_and_eval_only_built_do_not_share_noise():
    # TorchRL's SAC script: both ParallelEnvs from the same env_maker(seed=0); only the
    # training one gets set_seed(0)
    def batched():
        return ParallelEnv(2, EnvCreator(functools.partial(pendulum_p, 0)), mp_start_method="fork")

    train, evaluation = batched(), batched()
    try:
        train.set_seed(0)
        train_noise, eval_noise = _noise(_rollout(train, 200)), _noise(_rollout(evaluation, 200))
    finally:
        train.close()
        evaluation.close()
    for i in range(2):
        for j in range(2):
            assert abs(_correlation(train_noise[i], eval_noise[j])) < 0.2, (i, j)


def test_derive_seed_31_bits_is_seed_sequence_s_first_word():
    import numpy as np

    from cadiff_torchrl.envs.seeding import derive_seed

    for seed, path in ((0, (1, 0)), (7, (3, 5000)), (2**40, (2,))):
        word = int(np.random.SeedSequence([seed, *path]).generate_state(1)[0])
        assert derive_seed(seed, *path, bits=31) == word & 0x7FFFFFFF < 2**31
        assert derive_seed(seed, *path) < 2**63
    with pytest.raises(ValueError, match="bits must be 31 or 63"):
        derive_seed(0, bits=32)
