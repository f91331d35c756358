"""The recurrent encoder: acting carries its state, an update replays blocks of stored steps."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from cadiff_torchrl import BlockSampler, keys, make_env, make_recurrent_encoder
from cadiff_torchrl.frontend import CaDiffFrontEnd
from cadiff_torchrl.modules.recurrent_encoder import encode_blocks

HIDDEN, LATENT = 16, 8


def _policy(zeta):
    actor = TensorDictModule(
        nn.Sequential(nn.Linear(LATENT, 1), nn.Tanh()), [keys.LATENT], [keys.ACTION]
    )
    return TensorDictSequential(zeta, actor)


@pytest.fixture(scope="module")
def rollout():
    """230 Pendulum-P steps (a reset at step 200) acted by a recurrent encoder's policy."""
    torch.manual_seed(0)
    zeta = make_recurrent_encoder(2, 1, hidden=HIDDEN, latent_dim=LATENT)
    env = _with_encoder(make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, seed=0), zeta)
    with torch.no_grad():
        td = env.rollout(230, _policy(zeta), break_when_any_done=False)
    return zeta, td


def _with_encoder(env, zeta):
    """``env`` with what the recurrent encoder's acting reads (the front-end's transforms)."""
    return TransformedEnv(env, Compose(*CaDiffFrontEnd(encoder=zeta).env_transforms(1)))


def test_the_encoders_transforms_carry_the_state_and_pass_check_env_specs():
    zeta = make_recurrent_encoder(2, 1, hidden=HIDDEN, latent_dim=LATENT)
    env = _with_encoder(make_env("Pendulum-v1", pomdp="P", seed=0), zeta)
    check_env_specs(env)
    td = env.reset()
    assert td[keys.IS_INIT].all() and (td[keys.RECURRENT_STATE] == 0).all()
    assert td[keys.PREV_ACTION].shape == (1,)
    # around a ParallelEnv (the way TorchRL users wrap one), in the parent process
    parallel = _with_encoder(make_env("Pendulum-v1", pomdp="P", seed=0, num_envs=2), zeta)
    try:
        check_env_specs(parallel)
        with torch.no_grad():
            td = parallel.rollout(5, _policy(zeta))
    finally:
        parallel.close()  # its workers must not outlive a failing assertion
    assert td["next", keys.RECURRENT_STATE].shape == (2, 5, HIDDEN)
    torch.testing.assert_close(td["next", keys.RECURRENT_STATE], td[keys.RECURRENT_STATE_OUT])
    with pytest.raises(ValueError, match="burn_in"):
        make_recurrent_encoder(2, 1, burn_in=-1)


def test_acting_step_by_step_equals_one_pass_over_the_stored_steps(rollout):
    zeta, td = rollout
    assert td[keys.IS_INIT].squeeze(-1).nonzero().squeeze(-1).tolist() == [0, 200]
    torch.testing.assert_close(td["next", keys.RECURRENT_STATE], td[keys.RECURRENT_STATE_OUT])
    net = zeta.module
    with torch.no_grad():
        h = net.sequence(td[keys.OBSERVATION][None], td[keys.PREV_ACTION][None],
                         td[keys.IS_INIT].reshape(1, -1))  # fmt: skip
    torch.testing.assert_close(net.latent(h[0]), td[keys.LATENT], atol=1e-5, rtol=1e-5)


def test_a_reset_inside_a_block_starts_from_a_zero_state(rollout):
    zeta, td = rollout
    net = zeta.module
    block = td[190:220]  # episode 1's last 10 steps, then episode 2's first 20
    with torch.no_grad():
        h = net.sequence(block[keys.OBSERVATION][None], block[keys.PREV_ACTION][None],
                         block[keys.IS_INIT].reshape(1, -1))[0]  # fmt: skip
        alone = net.sequence(
            block[10:][keys.OBSERVATION][None],
            block[10:][keys.PREV_ACTION][None],
            torch.zeros(1, 20, dtype=torch.bool),
        )
    torch.testing.assert_close(h[10:], alone[0])  # nothing of episode 1 reaches episode 2
    torch.testing.assert_close(net.latent(h[10:]), td[200:220][keys.LATENT], atol=1e-5, rtol=1e-5)


def test_frontend_trains_on_the_blocks_targets_with_exact_next_latents(rollout):
    zeta, td = rollout
    net = zeta.module
    zeta = make_recurrent_encoder(2, 1, hidden=HIDDEN, latent_dim=LATENT, burn_in=4)
    zeta.load_state_dict(rollout[0].state_dict())  # the acting encoder, replayed with 4 rows
    front = CaDiffFrontEnd(encoder=zeta)
    # block 1 starts at the reset; block 2 starts mid-episode 1 and holds the reset at 200
    blocks = torch.stack([td[0:12], td[194:206]])
    blocks = blocks.exclude(keys.RECURRENT_STATE, keys.RECURRENT_STATE_OUT, keys.LATENT)
    rl_batch, _ = front(blocks)
    assert rl_batch.batch_size == (16,)
    z, nxt = rl_batch[keys.LATENT], rl_batch["next", keys.LATENT]
    assert z.requires_grad and not nxt.requires_grad
    # rows whose episode starts inside their block are the acting-time latents exactly
    acting = torch.cat([td[4:12], td[198:206]])[keys.LATENT]
    exact = torch.tensor([True] * 8 + [False] * 2 + [True] * 6)
    torch.testing.assert_close(z[exact], acting[exact], atol=1e-5, rtol=1e-5)
    assert (z[~exact] - acting[~exact]).abs().max() > 0  # 4 burn-in steps: not the same
    # s_tilde_{t+1}: the next row's latent inside an episode (block 1's last: acting's at 12)
    torch.testing.assert_close(nxt[:7], z[1:8].detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(nxt[7], td[12][keys.LATENT], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(nxt[10:15], z[11:16].detach(), atol=1e-5, rtol=1e-5)
    # at the episode end (step 199, row 9) one step on the stored final observation
    with torch.no_grad():
        h = net.sequence(blocks[1:][keys.OBSERVATION], blocks[1:][keys.PREV_ACTION],
                         blocks[1:][keys.IS_INIT].squeeze(-1))[0, 5]  # fmt: skip
        final, _ = net(td[199]["next", keys.OBSERVATION], td[199][keys.ACTION], h)
    torch.testing.assert_close(nxt[9], final, atol=1e-5, rtol=1e-5)
    assert (nxt[9] - z[10]).abs().max() > 1e-3  # not the next episode's first latent
    with pytest.raises(ValueError, match="blocks"):
        front(blocks.reshape(-1))


def test_encode_blocks_drops_the_burn_in_rows(rollout):
    zeta, td = rollout
    blocks = td[0:30].reshape(3, 10)
    z, h = encode_blocks(zeta.module, blocks, burn_in=6)
    assert z.shape == (3, 4, LATENT) and h.shape == (3, 4, HIDDEN)


def _steps(n: int, streams: int, start: int = 0) -> TensorDict:
    t = torch.arange(start, start + n, dtype=torch.float32).expand(streams, n)
    s = torch.arange(streams, dtype=torch.float32).unsqueeze(-1).expand(streams, n)
    return TensorDict({"t": t.clone(), "s": s.clone()}, batch_size=[streams, n])


@pytest.mark.parametrize("memmap", [False, True])
def test_block_sampler_gives_consecutive_steps_of_one_stream_and_never_crosses_the_cursor(
    tmp_path: Path, memmap: bool
):
    storage = (
        LazyMemmapStorage(60, ndim=2, scratch_dir=tmp_path) if memmap
        else LazyTensorStorage(60, ndim=2)
    )  # fmt: skip
    sampler = BlockSampler(burn_in=3, targets=2)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=50)
    seen_oldest = []
    for k in range(5):  # 30 steps per stream of 3: wraps after the 3rd batch of 7
        rb.extend(_steps(7, 3, start=7 * k))
        blocks = rb.sample().reshape(-1, 5)
        assert (blocks["t"].diff(dim=1) == 1).all()  # consecutive, across the wrap too
        assert (blocks["s"] == blocks["s"][:, :1]).all()  # one stream per block
        seen_oldest.append(float(blocks["t"].min()))
    assert seen_oldest[-1] >= 35 - 20  # only the 20 newest steps per stream are left
    state = sampler.state_dict()
    sampler.dumps(tmp_path / "s")
    other = BlockSampler(burn_in=3, targets=2)
    other.loads(tmp_path / "s")
    assert other.state_dict() == state


def test_block_sampler_on_a_one_stream_storage_and_its_errors():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), sampler=BlockSampler(burn_in=1, targets=3), batch_size=8
    )
    rb.extend(TensorDict({"t": torch.arange(3.0)}, batch_size=[3]))
    with pytest.raises(RuntimeError, match="at least block_len=4"):
        rb.sample()
    rb.extend(TensorDict({"t": torch.arange(3.0, 10.0)}, batch_size=[7]))
    assert (rb.sample()["t"].reshape(-1, 4).diff(dim=1) == 1).all()
    with pytest.raises(ValueError, match="multiple of block_len=4"):
        rb.sample(6)
    with pytest.raises(ValueError, match="burn_in"):
        BlockSampler(burn_in=-1, targets=2)
    with pytest.raises(ValueError, match="targets"):
        BlockSampler(burn_in=1, targets=0)
