"""make_env: composition, seeding and validation on real envs."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    ParallelEnv,
    TransformedEnv,
    check_env_specs,
)

from cadiff_torchrl import (
    CleanCopy,
    GaussianNoise,
    ObservationMask,
    Perturbation,
    make_env,
)

HOPPER, PENDULUM = "HopperBulletEnv-v0", "Pendulum-v1"


def _noise(td):
    return td["observation"] - td["observation_clean"], td["next", "reward"] - td[
        "next", "reward_clean"
    ]


def _rollout(env, steps=8, seed=0):
    torch.manual_seed(seed)  # the random policy's actions
    return env.rollout(steps, break_when_any_done=False)


def test_make_env_fused_perturbation_equals_the_separate_composition():
    fused = make_env(PENDULUM, pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=0)
    assert any(isinstance(t, Perturbation) for t in fused.transform)
    separate = TransformedEnv(
        GymEnv(PENDULUM),
        Compose(
            DoubleToFloat(),
            ObservationMask.pomdp(PENDULUM, "P"),
            CleanCopy(),
            GaussianNoise(0.1),
            GaussianNoise(0.1, in_keys=("reward",)),
        ),
    )
    separate.set_seed(0)
    for key in ("observation", "observation_clean"):
        assert fused.observation_spec[key] == separate.observation_spec[key], key
    for key in ("reward", "reward_clean"):
        assert fused.full_reward_spec[key] == separate.full_reward_spec[key], key
    a, b = _rollout(fused, 20), _rollout(separate, 20)
    # the same physics and actions: the clean entries agree exactly, the noise is on top
    assert torch.equal(a["observation_clean"], b["observation_clean"])
    assert torch.equal(a["next", "reward_clean"], b["next", "reward_clean"])
    obs_noise, reward_noise = _noise(a)
    assert (obs_noise != 0).all() and (reward_noise != 0).all()
    assert 0.03 < float(obs_noise.std()) < 0.2
    check_env_specs(fused, seed=0)


def test_hopper_pomdp_noise_specs_and_clean_return():
    env = make_env(HOPPER, pomdp="P", obs_noise=0.5, reward_noise=0.5, seed=0)
    check_env_specs(env, seed=0)
    torch.manual_seed(0)
    td = env.rollout(10)  # stops at the first done, so the whole rollout is one episode
    assert td["observation"].shape[-1] == 9
    obs_noise, reward_noise = _noise(td)
    assert (obs_noise != 0).all() and (reward_noise != 0).all()
    clean_return = td["next", "reward_clean"].sum()
    assert torch.allclose(td["next", "episode_reward_clean"][-1].sum(), clean_return)
    assert not torch.allclose(td["next", "episode_reward"][-1].sum(), clean_return)


def test_same_seed_same_trajectory_different_seed_different():
    a = _rollout(make_env(PENDULUM, pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=3))
    b = _rollout(make_env(PENDULUM, pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=3))
    c = _rollout(make_env(PENDULUM, pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=4))
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert not torch.allclose(_noise(a)[0], _noise(c)[0])


def test_eval_env_with_other_seed_does_not_replay_training_noise():
    train = _rollout(make_env(PENDULUM, obs_noise=0.1, reward_noise=0.1, seed=0), 20)
    evaluation = _rollout(make_env(PENDULUM, obs_noise=0.1, reward_noise=0.1, seed=1), 20)
    train_noise, eval_noise = _noise(train)[0].flatten(), _noise(evaluation)[0].flatten()
    # no shared values at any alignment
    assert not torch.isin(eval_noise, train_noise).any()


def test_parallel_make_env_workers_draw_independent_noise():
    env = make_env(HOPPER, pomdp="V", obs_noise=0.5, reward_noise=0.5, seed=0, num_envs=2)
    assert isinstance(env, ParallelEnv)
    check_env_specs(env, seed=0)
    td = env.rollout(6, break_when_any_done=False)
    obs_noise, reward_noise = _noise(td)
    assert not torch.isin(obs_noise[0].flatten(), obs_noise[1].flatten()).any()
    assert not torch.allclose(reward_noise[0], reward_noise[1])
    env.close()


def test_unseeded_envs_draw_different_noise():
    a = _rollout(make_env(PENDULUM, obs_noise=0.1))
    b = _rollout(make_env(PENDULUM, obs_noise=0.1))
    assert not torch.allclose(_noise(a)[0], _noise(b)[0])


@pytest.mark.parametrize("pomdp", ["p", "X", "PV"])
def test_bad_pomdp_raises(pomdp):
    with pytest.raises(ValueError, match="pomdp must be one of"):
        make_env(PENDULUM, pomdp=pomdp)


def test_unknown_env_for_preset_lists_supported():
    with pytest.raises(ValueError, match=r"no POMDP preset; supported: .*Pendulum-v1"):
        make_env("CartPole-v1", pomdp="P")


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("obs_noise", {"obs_noise": -1.0}),
        ("reward_noise", {"reward_noise": float("nan")}),
        ("num_envs", {"num_envs": 0}),
    ],
)
def test_bad_numbers_raise_naming_parameter(name, kwargs):
    with pytest.raises(ValueError, match=name):
        make_env(PENDULUM, **kwargs)


def test_per_dimension_obs_noise_is_respected():
    td = _rollout(make_env(PENDULUM, pomdp="P", obs_noise=[0.2, 0.0], seed=0), steps=20)
    noise = _noise(td)[0]
    assert (noise[:, 0] != 0).all()
    assert (noise[:, 1] == 0).all()


def test_per_dimension_obs_noise_of_wrong_length_raises():
    with pytest.raises(ValueError, match=r"obs_noise has 3 entries .* last dimension 2"):
        make_env(PENDULUM, pomdp="P", obs_noise=[0.1, 0.1, 0.1], seed=0)


def test_vector_reward_noise_raises():
    with pytest.raises(ValueError, match="reward_noise must be a scalar"):
        make_env(PENDULUM, reward_noise=[0.1, 0.2])


def test_make_env_normalises_exactly_what_the_bare_stack_returns():
    """normalisation appends ObservationNorm and RewardScaling; the result passes TorchRL's
    own spec check. (What the agent appends: tests/test_frontend.py, test_carry.py.)"""

    def build(**agent):
        return make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, seed=0, **agent)

    norm = dict(normalisation=((0.5, -0.5), (2.0, 4.0), 10.0))
    check_env_specs(build(**norm))
    torch.manual_seed(0)
    td = build(**norm).rollout(4)
    torch.manual_seed(0)
    raw = build().rollout(4)
    expected = (raw["observation"] - torch.tensor([0.5, -0.5])) / torch.tensor([2.0, 4.0])
    torch.testing.assert_close(td["observation"], expected)
    torch.testing.assert_close(td["next", "reward"], raw["next", "reward"] / 10.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"normalisation": ((0.0,), (1.0, 1.0), 1.0)}, "one value per observation"),
        ({"normalisation": ((0.0, 0.0), (1.0, 0.0), 1.0)}, "obs_scale > 0"),
        ({"normalisation": ((0.0, 0.0), (1.0, 1.0), 0.0)}, "reward_scale"),
        ({"normalisation": ((0.0,) * 3, (1.0,) * 3, 1.0)}, "width 2"),
        ({"normalisation": (1.0, 2.0)}, r"\(obs_loc, obs_scale, reward_scale\)"),
    ],
)
def test_bad_normalisation_arguments_name_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env("Pendulum-v1", pomdp="P", **kwargs)


def test_worker_seeds_follow_torchrl_s_own_seed_chain():
    from torchrl._utils import seed_generator  # the oracle: what ParallelEnv.set_seed uses

    from cadiff_torchrl.envs.factory import worker_seeds

    for seed in (0, 1, 12345, 2**31 - 1):
        chain = [seed]
        for _ in range(3):
            chain.append(seed_generator(chain[-1]))
        assert worker_seeds(seed, 4) == chain
