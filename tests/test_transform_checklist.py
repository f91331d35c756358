"""Every transform through the checklist TorchRL applies to its own (``TransformBase`` in
TorchRL's test suite): single / serial / parallel env, the transform inside and outside the
batched env, fork and spawn; no env; ``Compose``; as a module in a model; a replay buffer's
transform; the inverse pass. Plus a ``state_dict`` loaded into a differently built transform,
specs whose box excludes 0, and a parallel env stepped by hand (``step`` + ``step_mdp``), the
way that only ships the caller's action and state keys to the workers.

Factories are module-level functions so that spawned workers can unpickle them.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    EnvCreator,
    GymEnv,
    ObservationNorm,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
    check_env_specs,
    step_mdp,
)

from cadiff_torchrl import (
    CarryForward,
    CleanCopy,
    GaussianNoise,
    HistoryWindow,
    ObservationDropout,
    ObservationMask,
    Perturbation,
    UniformNoise,
)

PENDULUM = "Pendulum-v1"


def _carry_state() -> CarryForward:
    return CarryForward("s_hat", "prev_s_hat", shape=(2,))


TRANSFORMS = {
    "gaussian_obs": lambda: GaussianNoise(0.1),
    "gaussian_reward": lambda: GaussianNoise(0.1, in_keys=("reward",)),
    "uniform": lambda: UniformNoise(0.1),
    "mask": lambda: ObservationMask((0, 1)),
    "clean": lambda: CleanCopy(),
    "dropout": lambda: ObservationDropout(0.3, mask_key="obs_mask"),
    "perturbation": lambda: Perturbation((0, 1), obs_std=0.1, reward_std=0.1),
    "carry_action": lambda: CarryForward("action", "prev_action", shape=(1,)),
    "carry_state": _carry_state,
    "history": lambda: HistoryWindow(history=3),
}
NAMES = sorted(TRANSFORMS)
START_METHODS = ["fork", pytest.param("spawn", marks=pytest.mark.slow)]


def base_env() -> GymEnv:
    return GymEnv(PENDULUM)


def transformed_env(name: str) -> TransformedEnv:
    return TransformedEnv(base_env(), TRANSFORMS[name]())


def _check_and_close(env) -> None:
    try:
        check_env_specs(env, seed=0)
        td = env.rollout(5, break_when_any_done=False)
        assert torch.isfinite(td["next", "observation"]).all()
    finally:
        env.close()


@pytest.mark.parametrize("name", NAMES)
def test_single_trans_env_check(name):
    _check_and_close(transformed_env(name))


@pytest.mark.parametrize("name", NAMES)
def test_serial_trans_env_check(name):
    _check_and_close(SerialEnv(2, functools.partial(transformed_env, name)))


@pytest.mark.parametrize("start_method", START_METHODS)
@pytest.mark.parametrize("name", NAMES)
def test_parallel_trans_env_check(name, start_method):
    env = ParallelEnv(2, functools.partial(transformed_env, name), mp_start_method=start_method)
    _check_and_close(env)


@pytest.mark.parametrize("name", NAMES)
def test_trans_serial_env_check(name):
    _check_and_close(TransformedEnv(SerialEnv(2, base_env), TRANSFORMS[name]()))


@pytest.mark.parametrize("start_method", START_METHODS)
@pytest.mark.parametrize("name", NAMES)
def test_trans_parallel_env_check(name, start_method):
    inner = ParallelEnv(2, base_env, mp_start_method=start_method)
    _check_and_close(TransformedEnv(inner, TRANSFORMS[name]()))


# --- stored data: no env, Compose, a model, a replay buffer, the inverse ---

#: Transforms that only make sense inside an env (their input is the previous step).
ENV_ONLY = {"carry_action", "carry_state", "history"}


def _transitions() -> TensorDict:
    torch.manual_seed(0)
    env = base_env()
    env.set_seed(0)
    return env.rollout(6, break_when_any_done=False)


def _check_stored(name: str, before: TensorDict, after: TensorDict) -> None:
    """What each transform must have done to stored transitions (root and ``"next"``)."""
    for where in ((), ("next",)):
        obs, new = before[(*where, "observation")], after[(*where, "observation")]
        if name in ("gaussian_obs", "uniform"):
            assert new.shape == obs.shape and (new != obs).all()
        if name == "mask":
            assert torch.equal(new, obs[..., :2])
        if name == "perturbation":
            clean = after[(*where, "observation_clean")]
            assert torch.equal(clean, obs[..., :2]) and (new != clean).all()
        if name == "clean":
            assert torch.equal(after[(*where, "observation_clean")], obs)
        if name == "dropout":
            kept = after[(*where, "obs_mask")]
            assert torch.equal(new, obs * kept)
    if name in ("gaussian_reward", "perturbation"):
        assert (after["next", "reward"] != before["next", "reward"]).all()
    if name in ("clean", "perturbation"):
        assert torch.equal(after["next", "reward_clean"], before["next", "reward"])


@pytest.mark.parametrize("name", sorted(set(NAMES) - ENV_ONLY))
def test_transform_no_env(name):
    before = _transitions()
    after = TRANSFORMS[name]()(before.clone())
    _check_stored(name, before, after)


@pytest.mark.parametrize("name", sorted(set(NAMES) - ENV_ONLY))
def test_transform_compose(name):
    before = _transitions()
    after = Compose(TRANSFORMS[name]())(before.clone())
    _check_stored(name, before, after)


@pytest.mark.parametrize("name", sorted(set(NAMES) - ENV_ONLY))
def test_transform_model(name):
    # TorchRL's pattern: the transform as a module after a TensorDictModule
    before = _transitions()
    identity = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["copied"])
    after = TensorDictSequential(identity, TRANSFORMS[name]())(before.clone())
    assert torch.equal(after["copied"], before["observation"])
    _check_stored(name, before, after)


@pytest.mark.parametrize("name", sorted(set(NAMES) - ENV_ONLY))
def test_transform_rb(name):
    before = _transitions()
    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=6)
    rb.append_transform(TRANSFORMS[name]())
    rb.extend(before.clone())
    after = rb.storage.get(torch.arange(6))  # the stored rows, untouched
    assert torch.equal(after["observation"], before["observation"])
    sampled = rb.sample()
    assert sampled.batch_size == (6,)
    assert sampled["next", "observation"].shape[-1] == (
        2 if name in ("mask", "perturbation") else 3
    )


def test_env_only_transforms_on_stored_data():
    td = _transitions()
    with pytest.raises(NotImplementedError, match="env transform"):
        HistoryWindow(history=3)(td.clone())
    for name in ("carry_action", "carry_state"):  # the entry is stored already: a no-op
        assert TRANSFORMS[name]()(td.clone()).keys() == td.keys()


@pytest.mark.parametrize("name", NAMES)
def test_transform_inverse(name):
    # none of them has an inverse: the inverse pass (the action on its way to the env)
    # must leave the input unchanged
    transform = TRANSFORMS[name]()
    td = TensorDict({"action": torch.ones(4, 1), "observation": torch.ones(4, 3)}, [4])
    out = transform.inv(td.clone())
    assert torch.equal(out["action"], td["action"])
    assert out.keys() == td.keys()


# --- beyond the checklist ---


def _shifted_env() -> TransformedEnv:
    """Pendulum-P with the box shifted to [4, 6] on both kept entries: excludes 0."""
    return TransformedEnv(
        base_env(),
        Compose(
            ObservationMask((0, 1)), ObservationNorm(loc=5.0, scale=1.0, in_keys=["observation"])
        ),
    )


@pytest.mark.parametrize(
    "name", ["gaussian_obs", "uniform", "clean", "dropout", "carry_action", "history"]
)
def test_bounded_spec_that_excludes_zero(name):
    env = _shifted_env()
    assert float(env.observation_spec["observation"].space.low.min()) > 0
    env.append_transform(TRANSFORMS[name]())
    _check_and_close(env)


def test_dropout_widens_a_box_that_excludes_zero_and_keeps_the_rest():
    env = _shifted_env()
    env.append_transform(ObservationDropout(0.5))
    box = env.observation_spec["observation"].space
    assert box.low.tolist() == [0.0, 0.0] and box.high.tolist() == [6.0, 6.0]


def _reconfigured_pairs():
    """(as built, as the loaded state dict was built): a clean copy, then the transform."""
    return {
        "gaussian": (GaussianNoise(0.0), GaussianNoise([0.5, 0.0, 0.5])),
        "mask": (ObservationMask((0, 1)), ObservationMask((2,))),
        "perturbation": (
            Perturbation((0, 1), obs_std=0.0),
            Perturbation((2,), obs_std=0.5, reward_std=0.5),
        ),
    }


@pytest.mark.parametrize("name", ["gaussian", "mask", "perturbation"])
def test_state_dict_into_a_differently_built_transform_changes_data_and_specs(name):
    built, other = _reconfigured_pairs()[name]
    clean = [] if name == "perturbation" else [CleanCopy(in_keys=("observation",))]
    reference = TransformedEnv(base_env(), Compose(*clean, other))
    clean = [] if name == "perturbation" else [CleanCopy(in_keys=("observation",))]
    env = TransformedEnv(base_env(), Compose(*clean, built))
    env.observation_spec  # noqa: B018 (caches the built specs)
    env.load_state_dict(reference.state_dict())  # strict
    assert env.observation_spec == reference.observation_spec
    assert env.full_reward_spec == reference.full_reward_spec
    check_env_specs(env, seed=0)
    td = env.rollout(5, break_when_any_done=False)
    obs, obs_clean = td["observation"], td["observation_clean"]
    if name == "gaussian":  # noise on dims 0 and 2 only, now
        noise = obs - obs_clean
        assert (noise[:, [0, 2]] != 0).all() and (noise[:, 1] == 0).all()
    if name == "mask":
        assert torch.equal(obs, obs_clean[:, 2:])
    if name == "perturbation":
        noise = obs - obs_clean
        assert noise.shape[-1] == 1 and (noise != 0).all()
        assert (td["next", "reward"] != td["next", "reward_clean"]).all()


def test_state_dict_without_the_config_keeps_the_built_transform():
    # EnvCreator shares only tensordicts and ParallelEnv loads without strict
    env = TransformedEnv(base_env(), Perturbation((0, 1), obs_std=0.1))
    env.load_state_dict({}, strict=True)
    assert env.observation_spec["observation"].shape == (2,)
    assert float(env.transform.obs_std) == pytest.approx(0.1)


def test_bad_state_dict_values_raise_like_the_constructor():
    t = GaussianNoise(0.1)
    with pytest.raises(ValueError, match="std must be >= 0"):
        t.load_state_dict({"scale": torch.tensor(-1.0)})


def _policy_writing_s_hat() -> TensorDictModule:
    return TensorDictModule(
        lambda o: (o[..., :1].clamp(-2, 2), o[..., :2] + 1.0),
        in_keys=["observation"],
        out_keys=["action", "s_hat"],
    )


def _carry_and_window_env() -> TransformedEnv:
    return TransformedEnv(base_env(), Compose(_carry_state(), HistoryWindow(history=3)))


@pytest.mark.parametrize("start_method", START_METHODS)
def test_parallel_env_stepped_by_hand_carries_the_policy_key_and_the_window(start_method):
    env = ParallelEnv(2, EnvCreator(_carry_and_window_env), mp_start_method=start_method)
    policy = _policy_writing_s_hat()
    try:
        td = env.reset()
        observations = [td["observation"]]
        for _ in range(4):
            td = policy(td)
            s_hat = td["s_hat"].clone()
            td = env.step(td)
            # the worker saw the policy's s_hat, not zeros
            assert torch.equal(td["next", "prev_s_hat"], s_hat)
            window = td["next", "observation_history"]
            observations.append(td["next", "observation"])
            # the worker's window holds the last 3 observations
            for back in range(1, min(3, len(observations)) + 1):
                assert torch.equal(window[:, -back, :3], observations[-back])
            td = step_mdp(td)
    finally:
        env.close()


def test_carry_forward_without_its_source_raises_naming_the_key():
    env = TransformedEnv(base_env(), _carry_state())
    td = env.reset().exclude("s_hat")
    td["action"] = torch.zeros(1)
    with pytest.raises(KeyError, match="s_hat"):
        env.step(td)
