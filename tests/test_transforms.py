"""Perturbation and masking transforms on real Gymnasium / PyBullet envs."""

from __future__ import annotations

import math

import pybullet_envs_gymnasium  # noqa: F401  (registers the Bullet ids)
import pytest
import torch
from tensordict import TensorDict
from test_transform_checklist import TRANSFORMS as CHECKLIST
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
    check_env_specs,
)

from cadiff_torchrl import (
    POMDP_PRESETS,
    CleanCopy,
    GaussianNoise,
    ObservationDropout,
    ObservationMask,
    UniformNoise,
)
from cadiff_torchrl.envs.pomdp import MUJOCO_PRESETS

PENDULUM, HOPPER = "Pendulum-v1", "HopperBulletEnv-v0"

#: the separate perturbation transforms of the checklist, on Pendulum and Hopper here
TRANSFORMS = {
    name: CHECKLIST[name]
    for name in ("gaussian_obs", "gaussian_reward", "uniform", "mask", "clean", "dropout")
}


def composed() -> Compose:
    return Compose(
        ObservationMask((0, 1)),
        CleanCopy(),
        GaussianNoise(0.1),
        GaussianNoise(0.1, in_keys=("reward",)),
    )


def _env(env_id: str, transform) -> TransformedEnv:
    return TransformedEnv(GymEnv(env_id), transform)


@pytest.mark.parametrize("env_id", [PENDULUM, HOPPER])
@pytest.mark.parametrize("name", sorted(TRANSFORMS))
def test_each_transform_passes_check_env_specs(env_id, name):
    check_env_specs(_env(env_id, TRANSFORMS[name]()), seed=0)


@pytest.mark.parametrize("env_id", [PENDULUM, HOPPER])
def test_composed_transforms_pass_check_env_specs(env_id):
    check_env_specs(_env(env_id, composed()), seed=0)


def _pendulum_composed():
    return _env(PENDULUM, composed())


def test_serial_env_of_two_passes_check_env_specs():
    env = SerialEnv(2, _pendulum_composed)
    check_env_specs(env, seed=0)
    env.close()


def test_parallel_env_of_two_passes_check_env_specs_and_workers_draw_different_noise():
    # Noise without a private generator uses the worker's global RNG, which
    # ParallelEnv.set_seed seeds differently in each worker.
    env = ParallelEnv(2, _pendulum_composed)
    check_env_specs(env, seed=0)
    env.set_seed(0)
    td = env.rollout(5)
    noise = td["observation"] - td["observation_clean"]
    assert not torch.allclose(noise[0], noise[1])
    env.close()


def test_transforms_work_in_replay_buffer():
    data = TensorDict(
        {"observation": torch.zeros(64, 3), ("next", "reward"): torch.zeros(64, 1)},
        batch_size=[64],
    )
    rb = ReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
    rb.append_transform(ObservationMask((2, 0)))
    rb.append_transform(GaussianNoise(0.5, in_keys=(("next", "reward"),)))
    rb.append_transform(UniformNoise(0.5))
    rb.append_transform(ObservationDropout(0.5))
    rb.extend(data)
    sample = rb.sample()
    assert sample["observation"].shape == (16, 2)
    assert (sample["next", "reward"] != 0).all()
    assert sample["observation"].abs().max() <= 0.5


@pytest.mark.parametrize(
    "make",
    [
        lambda keys: ObservationMask((2, 0), in_keys=keys),
        lambda keys: GaussianNoise(0.5, in_keys=keys, generator=torch.Generator().manual_seed(0)),
        lambda keys: ObservationDropout(
            0.5, in_keys=keys, generator=torch.Generator().manual_seed(0)
        ),
    ],
    ids=["mask", "noise", "dropout"],
)
def test_buffer_transform_with_explicit_next_keys_transforms_each_entry_once(make):
    # TorchRL users list a buffer transform's keys as ("observation", ("next", "observation"))
    data = TensorDict(
        {"observation": torch.randn(8, 3), ("next", "observation"): torch.randn(8, 3)}, [8]
    )
    explicit = make(["observation", ("next", "observation")])(data.clone())
    implicit = make(["observation"])(data.clone())  # the root key: both places
    assert (explicit == implicit).all()
    assert explicit["next", "observation"].shape == implicit["observation"].shape


def test_reset_observation_is_perturbed():
    env = _env(PENDULUM, Compose(CleanCopy(), GaussianNoise(0.1)))
    td = env.reset()
    diff = td["observation"] - td["observation_clean"]
    assert (diff != 0).all()


def test_zero_std_is_identity():
    env = _env(
        PENDULUM, Compose(CleanCopy(), GaussianNoise(0.0), GaussianNoise(0.0, in_keys=("reward",)))
    )
    td = env.rollout(5)
    assert torch.equal(td["observation"], td["observation_clean"])
    assert torch.equal(td["next", "reward"], td["next", "reward_clean"])


# Large-sample statistics: N draws of N(0, std^2).
N = 200_000
K = 5.0  # tolerance in standard errors


@pytest.mark.parametrize("cls", [GaussianNoise, UniformNoise])
def test_noise_statistics_per_dim(cls):
    scale = torch.tensor([0.1, 0.5, 1.0, 2.0])
    t = cls(scale, generator=torch.Generator().manual_seed(1))
    eps = t(TensorDict({"observation": torch.zeros(N, 4)}, [N]))["observation"]
    std = scale if cls is GaussianNoise else scale / math.sqrt(3.0)  # U(-a, a) has std a/sqrt(3)
    # mean: standard error std/sqrt(N)
    assert (eps.mean(0).abs() <= K * std / math.sqrt(N)).all()
    # std: standard error of the sample std is about std/sqrt(2N) for a Gaussian,
    # and std*sqrt((9/5 - 1)/(4N)) for a uniform; sqrt(1/(2N)) bounds both.
    assert ((eps.std(0) - std).abs() <= K * std / math.sqrt(2 * N)).all()


def test_clean_copy_plus_injected_noise_equals_perturbed_exactly():
    std = torch.tensor([0.3, 0.7, 1.1])
    env = _env(
        PENDULUM,
        Compose(CleanCopy(), GaussianNoise(std, generator=torch.Generator().manual_seed(7))),
    )
    td = env.rollout(6)
    replay = torch.Generator().manual_seed(7)
    eps = [torch.randn(3, generator=replay) for _ in range(7)]  # reset + 6 steps
    # x + std * eps in one fused multiply-add (the kernel the fused Perturbation shares)
    expected = torch.stack(
        [torch.addcmul(td["observation_clean"][t], std, eps[t]) for t in range(6)]
    )
    assert torch.equal(td["observation"], expected)
    next_expected = torch.stack(
        [torch.addcmul(td["next", "observation_clean"][t], std, eps[t + 1]) for t in range(6)]
    )
    assert torch.equal(td["next", "observation"], next_expected)


def test_reward_noise_is_applied_to_next_reward():
    gen = torch.Generator().manual_seed(3)
    env = _env(
        PENDULUM, Compose(CleanCopy(), GaussianNoise(0.5, in_keys=("reward",), generator=gen))
    )
    td = env.rollout(4)
    replay = torch.Generator().manual_seed(3)
    eps = torch.stack([torch.randn(1, generator=replay) for _ in range(4)])
    assert torch.equal(td["next", "reward"], td["next", "reward_clean"] + 0.5 * eps)
    assert torch.equal(td["observation"], td["observation_clean"])


@pytest.mark.parametrize(
    ("env_id", "kind", "dim"),
    [
        ("HopperBulletEnv-v0", "P", 9),
        ("HopperBulletEnv-v0", "V", 6),
        ("Walker2DBulletEnv-v0", "P", 13),
        ("Walker2DBulletEnv-v0", "V", 9),
        ("AntBulletEnv-v0", "P", 17),
        ("AntBulletEnv-v0", "V", 11),
        ("HalfCheetahBulletEnv-v0", "P", 17),
        ("HalfCheetahBulletEnv-v0", "V", 9),
        ("Pendulum-v1", "P", 2),
        ("Pendulum-v1", "V", 1),
    ],
)
def test_pomdp_preset_dimensions(env_id, kind, dim):
    assert len(ObservationMask.pomdp(env_id, kind).keep) == dim


@pytest.mark.parametrize("env_id", sorted(set(POMDP_PRESETS) - set(MUJOCO_PRESETS)))
def test_pomdp_presets_are_disjoint_cover_and_keep_base_values(env_id):
    # (the MuJoCo presets: tests/test_mujoco_presets.py, skipped without mujoco)
    obs_dim, presets = POMDP_PRESETS[env_id]
    p, v = set(presets["P"]), set(presets["V"])
    assert not p & v
    assert p | v == set(range(obs_dim))
    for kind in ("P", "V"):
        full_copy = CleanCopy(in_keys=("observation",))
        mask = ObservationMask.pomdp(env_id, kind)
        env = _env(env_id, Compose(full_copy, mask))
        assert env.observation_spec["observation"].shape == (len(mask.keep),)
        td = env.rollout(4)
        full = td["observation_clean"]
        assert full.shape[-1] == obs_dim
        assert torch.equal(td["observation"], full[..., list(mask.keep)])
        assert torch.equal(
            td["next", "observation"], td["next", "observation_clean"][..., list(mask.keep)]
        )
        env.close()


def test_mask_keeps_given_order_and_slices_bounds():
    base = GymEnv(PENDULUM)
    env = TransformedEnv(base, ObservationMask((2, 0)))
    spec = env.observation_spec["observation"]
    base_spec = base.observation_spec["observation"]
    assert torch.equal(spec.space.high, base_spec.space.high[[2, 0]])
    assert torch.equal(spec.space.low, base_spec.space.low[[2, 0]])


# --- bad input -----------------------------------------------------------------


@pytest.mark.parametrize("std", [-0.1, float("nan"), float("inf"), [0.1, -1.0]])
def test_bad_std_raises_naming_std(std):
    with pytest.raises(ValueError, match="std"):
        GaussianNoise(std)


def test_std_type_error():
    with pytest.raises(TypeError, match="std"):
        GaussianNoise("0.1")


def test_std_length_mismatch_raises_with_observed_dim():
    with pytest.raises(ValueError, match=r"std has 2 entries .* last dimension 3"):
        _ = _env(PENDULUM, GaussianNoise([0.1, 0.2])).observation_spec


@pytest.mark.parametrize(
    ("keep", "match"), [((), "at least one"), ((0, 0), "duplicate"), ((-1,), ">= 0")]
)
def test_bad_keep_raises_at_construction(keep, match):
    with pytest.raises(ValueError, match=match):
        ObservationMask(keep)


def test_out_of_range_keep_raises_with_observed_dim():
    with pytest.raises(ValueError, match=r"keep=\[0, 5\].*dimension 3"):
        _ = _env(PENDULUM, ObservationMask((0, 5))).observation_spec


def test_unknown_env_preset_lists_supported():
    with pytest.raises(ValueError, match="HopperBulletEnv-v0"):
        ObservationMask.pomdp("CartPole-v1", "P")


def test_bad_preset_kind():
    with pytest.raises(ValueError, match="'P' or 'V'"):
        ObservationMask.pomdp(PENDULUM, "X")


@pytest.mark.parametrize("p", [-0.1, 1.0, float("nan")])
def test_bad_dropout_p(p):
    with pytest.raises(ValueError, match="p must be"):
        ObservationDropout(p)


def test_dropout_rate_and_mask():
    t = ObservationDropout(0.25, mask_key="obs_mask", generator=torch.Generator().manual_seed(0))
    td = t(TensorDict({"observation": torch.ones(N, 4)}, [N]))
    kept = td["obs_mask"].float()
    # Bernoulli(0.75) mean, standard error sqrt(p(1-p)/N)
    assert (kept.mean(0) - 0.75).abs().max() <= K * math.sqrt(0.25 * 0.75 / N)
    assert torch.equal(td["observation"], kept)
