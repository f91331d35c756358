"""Tests for the recurrent encoder zeta and its history window (docs/method.md §3)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import GymEnv, InitTracker, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import GRUModule

from cadiff_torchrl import keys, make_env
from cadiff_torchrl.envs.history import (
    HistoryWindow,
    encoder_transforms,
    history_from_trajectory,
    next_history,
)
from cadiff_torchrl.modules.encoder import WindowGRUEncoder, make_encoder

H = 4
OBS_DIM, ACT_DIM = 2, 1  # Pendulum-P: (cos, sin); torque


def _pendulum_p(max_steps: int = 7, seed: int = 0) -> TransformedEnv:
    """Pendulum-P with obs noise, short episodes (so resets occur), InitTracker, window."""
    env = make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, seed=seed)
    env.append_transform(StepCounter(max_steps=max_steps, step_count_key="short_count"))
    env.append_transform(InitTracker())
    return encoder_transforms(env, history=H)


def _encoder(seed: int = 0) -> TensorDictModule:
    torch.manual_seed(seed)  # tests may seed; the library never does
    return make_encoder(OBS_DIM, ACT_DIM, hidden=16, latent_dim=6)


def _actor(latent_dim: int = 6) -> TensorDictModule:
    torch.manual_seed(1)
    net = nn.Sequential(nn.Linear(latent_dim, ACT_DIM), nn.Tanh())
    return TensorDictModule(lambda z: 2.0 * net(z), in_keys=[keys.LATENT], out_keys=["action"])


@pytest.fixture(scope="module")
def rollout() -> TensorDict:
    """30 steps of Pendulum-P, episodes of 7 steps, acting through zeta (step by step)."""
    env = _pendulum_p()
    policy = TensorDictSequential(_encoder(), _actor())
    with torch.no_grad():
        return env.rollout(30, policy, break_when_any_done=False)


def test_reset_window_holds_only_the_first_observation(rollout: TensorDict) -> None:
    starts = rollout["is_init"].squeeze(-1)
    assert starts.sum() == 5  # steps 0, 7, 14, 21, 28
    window = rollout[keys.HISTORY][starts]  # (5, H, row)
    assert torch.equal(window[:, :, -1], torch.tensor([[0.0, 0.0, 0.0, 1.0]]).expand(5, H))
    assert torch.equal(window[:, :-1], torch.zeros_like(window[:, :-1]))
    assert torch.equal(window[:, -1, :OBS_DIM], rollout["observation"][starts])
    assert torch.equal(window[:, -1, OBS_DIM:-1], torch.zeros(5, ACT_DIM))


def test_window_rows_are_observation_and_previous_action(rollout: TensorDict) -> None:
    t = 12  # 5 steps into the second episode: window fully valid
    window = rollout[keys.HISTORY][t]
    assert torch.equal(window[:, -1], torch.ones(H))
    assert torch.equal(window[:, :OBS_DIM], rollout["observation"][t - H + 1 : t + 1])
    assert torch.equal(window[:, OBS_DIM:-1], rollout["action"][t - H : t])


def test_next_window_is_the_window_of_the_next_step(rollout: TensorDict) -> None:
    not_done = ~rollout["next", "done"].squeeze(-1)[:-1]
    nxt, cur = rollout["next", keys.HISTORY][:-1], rollout[keys.HISTORY][1:]
    assert torch.equal(nxt[not_done], cur[not_done])
    assert not torch.equal(nxt[~not_done], cur[~not_done])  # reset windows differ


def test_next_window_can_be_rebuilt_from_the_stored_transition(rollout: TensorDict) -> None:
    rebuilt = next_history(rollout[keys.HISTORY], rollout["next", "observation"], rollout["action"])
    assert torch.equal(rebuilt, rollout["next", keys.HISTORY])
    with pytest.raises(ValueError, match="does not match"):
        next_history(rollout[keys.HISTORY], rollout["next", "observation"][:-1], rollout["action"])


def test_online_window_equals_offline_window_from_trajectory(rollout: TensorDict) -> None:
    offline = history_from_trajectory(
        rollout["observation"], rollout["action"], rollout["is_init"], history=H
    )
    assert torch.equal(offline, rollout[keys.HISTORY])


def test_step_by_step_encoding_equals_batched_sequence_encoding(rollout: TensorDict) -> None:
    zeta = _encoder()
    with torch.no_grad():
        seq = zeta(rollout.exclude(keys.LATENT).copy())[keys.LATENT]  # [T]
        bt = zeta(rollout.exclude(keys.LATENT).reshape(5, 6))[keys.LATENT]  # [B, T]
    torch.testing.assert_close(seq, rollout[keys.LATENT], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(bt.reshape(30, -1), seq, rtol=1e-5, atol=1e-6)


def test_window_encoding_equals_gru_carried_from_episode_start() -> None:
    """Within the first H steps the window GRU is the recurrent GRU reset at is_init."""
    torch.manual_seed(0)
    net = WindowGRUEncoder(obs_dim=OBS_DIM, action_dim=ACT_DIM, hidden=8, latent_dim=4)
    obs, act = torch.randn(1, 6, OBS_DIM), torch.randn(1, 6, ACT_DIM)
    is_init = torch.tensor([[True, False, False, True, False, False]])
    windows = history_from_trajectory(obs, act, is_init, history=H)  # episodes of 3 < H
    with torch.no_grad():
        got = net(windows)[0]
        for start in (0, 3):
            rows = windows[0, start + 2, -3:]  # the episode's 3 rows, oldest first
            out, _ = net.gru(rows.unsqueeze(0))  # zero initial hidden state
            expected = net.norm(net.head(out[0]))
            torch.testing.assert_close(got[start : start + 3], expected, rtol=1e-5, atol=1e-6)


def test_window_encoding_equals_torchrl_gru_module_carried_by_the_env() -> None:
    """Episodes of 3 < H steps: zeta == TorchRL GRUModule (primer + is_init), same weights."""
    env = _pendulum_p(max_steps=3, seed=2)
    zeta = _encoder()
    net = zeta.module
    gru = GRUModule(gru=net.gru, in_keys=["row", "rs"], out_keys=["feat", ("next", "rs")])
    env.append_transform(gru.make_tensordict_primer())
    carried = TensorDictSequential(
        TensorDictModule(lambda w: w[..., -1, :], in_keys=[keys.HISTORY], out_keys=["row"]),
        gru,
        TensorDictModule(lambda f: net.norm(net.head(f)), in_keys=["feat"], out_keys=["z_gru"]),
    )
    with torch.no_grad():
        data = env.rollout(
            12, TensorDictSequential(carried, zeta, _actor()), break_when_any_done=False
        )
    assert data["is_init"].sum() == 4
    torch.testing.assert_close(data["z_gru"], data[keys.LATENT], rtol=1e-5, atol=1e-6)


def test_padding_content_never_reaches_the_output() -> None:
    torch.manual_seed(0)
    net = WindowGRUEncoder(obs_dim=OBS_DIM, action_dim=ACT_DIM, hidden=8, latent_dim=4)
    window = torch.randn(3, H, OBS_DIM + ACT_DIM + 1)
    window[..., -1] = torch.tensor([0.0, 0.0, 1.0, 1.0])
    window[..., :2, :-1] = 0.0
    leaked = window.clone()
    leaked[..., :2, :-1] = torch.randn(3, 2, OBS_DIM + ACT_DIM) * 10  # a "previous episode"
    torch.testing.assert_close(net(window), net(leaked), rtol=0, atol=0)
    full = window.clone()
    full[..., -1] = 1.0
    assert (net(full) - net(window)).abs().max() > 1e-3  # valid rows do change it


def test_output_is_layer_normalised_units(rollout: TensorDict) -> None:
    z = rollout[keys.LATENT]
    torch.testing.assert_close(z.mean(-1), torch.zeros(30), rtol=0, atol=1e-5)
    torch.testing.assert_close(z.var(-1, unbiased=False), torch.ones(30), rtol=0, atol=1e-3)
    assert z.std(0).min() > 1e-3  # and varies with the history


def test_check_env_specs_on_pendulum_p_single_and_batched() -> None:
    check_env_specs(_pendulum_p(), seed=0)
    batched = encoder_transforms(
        SerialEnv(2, lambda: make_env("Pendulum-v1", pomdp="P", obs_noise=0.1)), history=H
    )
    check_env_specs(batched, seed=0)
    assert batched.observation_spec[keys.HISTORY].shape == (2, H, OBS_DIM + ACT_DIM + 1)


def test_partial_reset_restarts_only_the_reset_window() -> None:
    env = encoder_transforms(SerialEnv(2, lambda: GymEnv("Pendulum-v1")), history=H)
    env.set_seed(0)
    td = env.reset()
    for _ in range(3):
        td = env.step_and_maybe_reset(env.rand_action(td))[1]
    before = td[keys.HISTORY].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)[keys.HISTORY]
    assert torch.equal(after[0, :, -1], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    assert torch.equal(after[1], before[1])


def test_collector_rollout_on_pendulum_p_acts_through_the_encoder() -> None:
    env = _pendulum_p(max_steps=20, seed=1)
    zeta = _encoder()
    policy = TensorDictSequential(zeta, _actor())
    collector = Collector(env, policy, frames_per_batch=50, total_frames=100)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    data = torch.cat(batches, dim=0)
    assert data.batch_size == (100,)
    assert data["is_init"].sum() == 5  # resets at 0, 20, 40, 60, 80 reached the window
    offline = history_from_trajectory(
        data["observation"], data["action"], data["is_init"], history=H
    )
    assert torch.equal(offline, data[keys.HISTORY])
    with torch.no_grad():
        again = zeta(data.exclude(keys.LATENT))[keys.LATENT]
    torch.testing.assert_close(again, data[keys.LATENT], rtol=1e-5, atol=1e-6)


def test_replay_encodes_both_windows_of_a_replay_buffer_batch(rollout: TensorDict) -> None:
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    rb.extend(rollout.exclude(keys.LATENT))
    batch = rb.sample()
    snapshot = batch.clone()
    zeta = _encoder()
    rows, s_t, s_next = zeta.replay(batch)
    assert rows is batch and (batch == snapshot).all()  # the transitions, unchanged
    assert keys.LATENT not in batch
    with torch.no_grad():
        ref_t = zeta.module(batch[keys.HISTORY])
        ref_next = zeta.module(batch["next", keys.HISTORY])
    torch.testing.assert_close(s_t, ref_t, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(s_next, ref_next, rtol=1e-5, atol=1e-6)
    assert s_t.requires_grad and not s_next.requires_grad  # zeta(o_{t+1}): no graph
    s_t.sum().backward()
    for name, p in zeta.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert zeta.replay(batch, with_next=False)[2] is None


def test_replay_on_time_batch(rollout: TensorDict) -> None:
    _, s_t, s_next = _encoder().replay(rollout[:28].reshape(4, 7))
    assert s_t.shape == s_next.shape == (4, 7, 6)
    assert torch.isfinite(s_t).all() and torch.isfinite(s_next).all()


@pytest.mark.parametrize("history", [0, -1, 2.5, True])
def test_history_window_rejects_bad_history(history: object) -> None:
    with pytest.raises(ValueError, match="history"):
        HistoryWindow(history=history)  # type: ignore[arg-type]


def test_history_window_rejects_clean_observation_key() -> None:
    with pytest.raises(ValueError, match="clean"):
        HistoryWindow(history=2, observation_key=keys.OBSERVATION_CLEAN)
    with pytest.raises(ValueError, match="clean"):
        make_encoder(2, 1, in_key=keys.OBSERVATION_CLEAN)


def test_encoder_rejects_bad_windows_and_sizes() -> None:
    net = WindowGRUEncoder(obs_dim=OBS_DIM, action_dim=ACT_DIM, hidden=4, latent_dim=2)
    with pytest.raises(ValueError, match="shape"):
        net(torch.zeros(3, H, 5))
    bad = torch.zeros(3, H, 4)
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        net(bad)
    holes = torch.zeros(1, H, 4)
    holes[..., -1] = torch.tensor([1.0, 0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="suffix"):
        net(holes)
    with pytest.raises(ValueError, match="latent_dim"):
        WindowGRUEncoder(obs_dim=2, action_dim=1, latent_dim=1)
    with pytest.raises(ValueError, match="hidden"):
        WindowGRUEncoder(obs_dim=2, action_dim=1, hidden=0)


def test_offline_builder_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="share"):
        history_from_trajectory(
            torch.zeros(5, 2), torch.zeros(4, 1), torch.zeros(5, dtype=torch.bool), history=2
        )


def test_no_key_read_by_encoder_or_window_is_clean() -> None:
    zeta = make_encoder(OBS_DIM, ACT_DIM)
    assert not any(keys.is_clean_key(k) for k in zeta.in_keys)
    env = _pendulum_p()
    window = next(t for t in env.transform if isinstance(t, HistoryWindow))
    assert not any(keys.is_clean_key(k) for k in window.in_keys)
