"""Encoder zeta: the library's recurrent encoder (carried GRU, replayed blocks) vs the window
GRU (transforms) vs TorchRL's ``GRUModule`` on ``SliceSampler`` slices.

Measures, on this machine's CPU:
  1. acting cost at batch 1 (module only, and a full Pendulum-P env step + policy);
  2. training cost for a batch of 256 transitions that needs zeta(o_t) and zeta(o_{t+1})
     (replay sampling + forward + backward);
  3. effect: R^2 of Pendulum's hidden angular velocity recovered from Pendulum-P
     (cos, sin + Gaussian noise) by zeta + a linear head after a short supervised fit,
     on held-out episodes. H = 1 is the Markov (no-history) reference.

Run: python benchmarks/experiments/bench_encoder.py [--noise 0.1] [--fit-steps 800]
Prints measured numbers only.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.envs import CatTensors, GymEnv, InitTracker
from torchrl.envs.transforms import LastAction
from torchrl.modules import GRUModule, set_recurrent_mode

from benchmarks.kit import interleaved, time_ms
from cadiff_torchrl import BlockSampler, keys, make_env
from cadiff_torchrl.envs.history import encoder_transforms, history_from_trajectory
from cadiff_torchrl.modules.encoder import WindowEncoder, make_encoder
from cadiff_torchrl.modules.recurrent_encoder import RecurrentGRUEncoder, encode_blocks

OBS, ACT, HIDDEN, LATENT, EP_LEN = 2, 1, 64, 16, 200
#: (burn_in, targets) of the library's BlockSampler; the first is the recipe's default.
BLOCKS = [(16, 8), (16, 16), (32, 8)]


def timeit(fn: Callable[[], object], *, repeat: int) -> str:
    """``min / median`` wall time of ``fn`` over ``repeat`` calls, in us (``kit.time_ms``).

    The machine is shared, so the minimum is the best estimate of the intrinsic cost;
    the median shows the contention.
    """
    t = time_ms(fn, repeats=repeat, warmup=10)
    return f"{1e3 * t.min:9.1f} / {1e3 * t.median:9.1f}"


def print_interleaved(fns: dict[str, Callable[[], object]], *, rounds: int, scale: float) -> None:
    """``kit.interleaved``: each fn once per round, so the designs share the contention;
    printed as min / median ms times ``scale``."""
    for name, t in interleaved(fns, rounds=rounds).items():
        print(f"{name} {scale * t.min:9.2f} / {scale * t.median:9.2f}")


# ----------------------------------------------------------------------------- models
def make_gru_module() -> TensorDictSequential:
    """Design (a): GRUModule over [o_t, a_{t-1}], hidden carried in ("next", "rs")."""
    gru = GRUModule(
        input_size=OBS + ACT, hidden_size=HIDDEN, in_keys=["gru_in", "rs"],
        out_keys=["feat", ("next", "rs")],
    )  # fmt: skip
    head = nn.Sequential(nn.Linear(HIDDEN, LATENT), nn.LayerNorm(LATENT, elementwise_affine=False))
    return TensorDictSequential(
        gru, TensorDictModule(head, in_keys=["feat"], out_keys=[keys.LATENT])
    )


def actor() -> TensorDictModule:
    return TensorDictModule(
        nn.Sequential(nn.Linear(LATENT, ACT), nn.Tanh()),
        in_keys=[keys.LATENT],
        out_keys=[keys.ACTION],
    )


# ----------------------------------------------------------------------------- acting
def bench_acting(histories: list[int]) -> None:
    print("\n== acting, batch 1 (no_grad) ==")
    zeta_a = make_gru_module()
    td = TensorDict(
        gru_in=torch.zeros(OBS + ACT), rs=torch.zeros(1, HIDDEN), is_init=torch.ones(1).bool()
    )
    print("times are min / median over repeats")
    with torch.no_grad():
        us = timeit(lambda: zeta_a(td.clone(False)), repeat=1000)
    print(f"(a) GRUModule step                   module: {us} us")
    net_c = RecurrentGRUEncoder(obs_dim=OBS, action_dim=ACT, hidden=HIDDEN, latent_dim=LATENT)
    obs, prev, state = torch.zeros(1, OBS), torch.zeros(1, ACT), torch.zeros(1, HIDDEN)
    with torch.no_grad():
        us = timeit(lambda: net_c(obs, prev, state), repeat=1000)
    print(f"(c) recurrent encoder step           module: {us} us")
    for h in histories:
        zeta_b = make_encoder(OBS, ACT, hidden=HIDDEN, latent_dim=LATENT)
        w = TensorDict({keys.HISTORY: torch.ones(h, OBS + ACT + 1)}, batch_size=[])
        with torch.no_grad():
            us = timeit(lambda zeta_b=zeta_b, w=w: zeta_b(w.clone(False)), repeat=1000)
        print(f"(b) window GRU H={h:<3d}                module: {us} us")

    bench_env_steps(zeta_a, histories)


def bench_env_steps(zeta_a: TensorDictSequential, histories: list[int], rounds: int = 9) -> None:
    """Pendulum-P env step + policy; designs interleaved per round so contention is shared."""
    steps = 200
    env_a = make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, seed=0)
    env_a.append_transform(InitTracker())
    env_a.append_transform(LastAction())
    env_a.append_transform(
        CatTensors(in_keys=[keys.OBSERVATION, "last_action"], out_key="gru_in", del_keys=False)
    )
    env_a.append_transform(zeta_a[0].make_tensordict_primer())
    runs = {"(a) env step + GRUModule policy     ": (env_a, TensorDictSequential(zeta_a, actor()))}
    for h in histories:
        env_b = make_env("Pendulum-v1", pomdp="P", obs_noise=0.1, seed=0)
        policy_b = TensorDictSequential(
            make_encoder(OBS, ACT, hidden=HIDDEN, latent_dim=LATENT), actor()
        )
        runs[f"(b) env step + window policy H={h:<3d}"] = (
            encoder_transforms(env_b, history=h),
            policy_b,
        )
    print("(us per step)")
    with torch.no_grad():
        print_interleaved(
            {name: lambda e=e, p=p: e.rollout(steps, p) for name, (e, p) in runs.items()},
            rounds=rounds,
            scale=1e3 / steps,
        )


# ----------------------------------------------------------------------------- data
def collect(num_episodes: int, noise: float, seed: int) -> TensorDict:
    """Random-torque Pendulum episodes; observation = (cos, sin) + noise (Pendulum-P)."""
    env = GymEnv("Pendulum-v1")
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    n = num_episodes * EP_LEN
    actions = 4.0 * torch.rand(n, ACT, generator=gen) - 2.0
    it = iter(actions)
    data = env.rollout(n, lambda td: td.set("action", next(it)), break_when_any_done=False)
    data = data.reshape(num_episodes, EP_LEN)
    full = data["observation"]
    obs = full[..., :OBS] + noise * torch.randn(full[..., :OBS].shape, generator=gen)
    is_init = torch.zeros(num_episodes, EP_LEN, dtype=torch.bool)
    is_init[:, 0] = True
    prev = torch.cat([torch.zeros_like(data["action"][:, :1]), data["action"][:, :-1]], 1)
    return TensorDict(
        {
            "obs": obs, "action": data["action"], "is_init": is_init, "omega": full[..., 2:3],
            "gru_in": torch.cat([obs, prev], -1),
            "rs": torch.zeros(num_episodes, EP_LEN, 1, HIDDEN),
            "episode": torch.arange(num_episodes).unsqueeze(-1).expand(-1, EP_LEN),
        },
        batch_size=[num_episodes, EP_LEN],
    )  # fmt: skip


def r2(pred: torch.Tensor, target: torch.Tensor) -> float:
    return float(1 - (pred - target).square().sum() / (target - target.mean()).square().sum())


# ----------------------------------------------------------------------------- fitting
def fit_window(train: TensorDict, test: TensorDict, h: int, steps: int, seed: int) -> float:
    torch.manual_seed(seed)
    zeta = make_encoder(OBS, ACT, hidden=HIDDEN, latent_dim=LATENT).module
    probe = nn.Linear(LATENT, 1)
    opt = torch.optim.Adam([*zeta.parameters(), *probe.parameters()], lr=3e-3)
    win = history_from_trajectory(train["obs"], train["action"], train["is_init"], history=h)
    win, omega = win.flatten(0, 1), train["omega"].flatten(0, 1)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(win.shape[0], (256,), generator=gen)
        loss = (probe(zeta(win[idx])) - omega[idx]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    test_win = history_from_trajectory(test["obs"], test["action"], test["is_init"], history=h)
    with torch.no_grad():
        return r2(probe(zeta(test_win)), test["omega"])


def fit_gru_module(train: TensorDict, test: TensorDict, steps: int, seed: int) -> float:
    torch.manual_seed(seed)
    zeta = make_gru_module()
    probe = nn.Linear(LATENT, 1)
    opt = torch.optim.Adam([*zeta.parameters(), *probe.parameters()], lr=3e-3)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(train.numel()),
        sampler=SliceSampler(slice_len=32, traj_key="episode"),
        batch_size=256,
    )
    rb.extend(train.flatten(0, 1))
    for _ in range(steps):
        batch = rb.sample().reshape(8, 32)  # slices start with a zero hidden state
        with set_recurrent_mode(True):
            z = zeta(batch)[keys.LATENT]
        loss = (probe(z) - batch["omega"]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad(), set_recurrent_mode(True):  # carried from episode start, as acting
        return r2(probe(zeta(test.clone())[keys.LATENT]), test["omega"])


def fit_recurrent(
    train: TensorDict, test: TensorDict, steps: int, seed: int, burn_in: int, targets: int
) -> float:
    """(c) the library's encoder: trained on ``BlockSampler`` blocks (``burn_in`` context rows,
    loss on the last ``targets``), tested carried from each episode's start (acting)."""
    torch.manual_seed(seed)
    net = RecurrentGRUEncoder(obs_dim=OBS, action_dim=ACT, hidden=HIDDEN, latent_dim=LATENT)
    probe = nn.Linear(LATENT, 1)
    opt = torch.optim.Adam([*net.parameters(), *probe.parameters()], lr=3e-3)
    sampler = BlockSampler(burn_in=burn_in, targets=targets)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(train.numel(), ndim=2),
        sampler=sampler,
        batch_size=256 // targets * sampler.block_len,
    )
    rb.extend(_steps(train))  # [episode, time]: one stream per episode
    for _ in range(steps):
        blocks = rb.sample().reshape(-1, sampler.block_len)
        z, _ = encode_blocks(net, blocks, burn_in)
        loss = (probe(z) - blocks[:, burn_in:]["omega"]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():  # carried from the episode start, as acting
        test_steps = _steps(test)
        h = net.sequence(test_steps[keys.OBSERVATION], test_steps[keys.PREV_ACTION],
                         test_steps[keys.IS_INIT])  # fmt: skip
        return r2(probe(net.latent(h)), test["omega"])


def _steps(data: TensorDict) -> TensorDict:
    """The stored steps the library's encoder reads (``[episode, time]``)."""
    prev = data["gru_in"][..., OBS:]
    return TensorDict(
        {keys.OBSERVATION: data["obs"], keys.PREV_ACTION: prev, keys.IS_INIT: data["is_init"],
         "omega": data["omega"]},
        batch_size=data.batch_size,
    )  # fmt: skip


def bench_effect(noise: float, steps: int, histories: list[int], seeds: list[int]) -> None:
    print(f"\n== effect: R^2 of hidden angular velocity, Pendulum-P noise {noise}, "
          f"{steps} Adam steps x 256, 40 train / 10 test episodes, seeds {seeds} ==")  # fmt: skip
    train, test = collect(40, noise, seed=100), collect(10, noise, seed=200)
    for h in [1, *histories]:
        t0 = time.perf_counter()
        scores = [fit_window(train, test, h, steps, s) for s in seeds]
        dt = (time.perf_counter() - t0) / len(seeds)
        print(f"(b) window H={h:<3d}         R^2 = {_fmt(scores)}   fit {dt:5.1f} s")
    t0 = time.perf_counter()
    scores = [fit_gru_module(train, test, steps, s) for s in seeds]
    dt = (time.perf_counter() - t0) / len(seeds)
    print(f"(a) GRUModule slices 32   R^2 = {_fmt(scores)}   fit {dt:5.1f} s")
    for burn_in, targets in BLOCKS:
        t0 = time.perf_counter()
        scores = [fit_recurrent(train, test, steps, s, burn_in, targets) for s in seeds]
        dt = (time.perf_counter() - t0) / len(seeds)
        print(
            f"(c) recurrent, blocks {burn_in}+{targets:<3d} R^2 = {_fmt(scores)}   fit {dt:5.1f} s"
        )


def _fmt(scores: list[float]) -> str:
    mean = statistics.mean(scores)
    sd = statistics.stdev(scores) if len(scores) > 1 else 0.0
    return f"{mean:.3f} +- {sd:.3f} ({', '.join(f'{s:.3f}' for s in scores)})"


# ----------------------------------------------------------------------------- training cost
def bench_training(histories: list[int]) -> None:
    print("\n== training batch of 256 transitions: zeta(o_t) and zeta(o_{t+1}), fwd+bwd ==")
    data = collect(50, 0.1, seed=300)
    zeta_a = make_gru_module()
    rb_a = ReplayBuffer(
        storage=LazyTensorStorage(data.numel()),
        sampler=SliceSampler(slice_len=33, traj_key="episode"),
        batch_size=8 * 33,
    )
    rb_a.extend(data.flatten(0, 1))

    def step_a() -> None:
        batch = rb_a.sample().reshape(8, 33)  # 8 x 32 transitions (+1 step for o_{t+1})
        with set_recurrent_mode(True):
            z = zeta_a(batch)[keys.LATENT]
        (z[:, :-1].sum() + z[:, 1:].square().sum()).backward()

    fns: dict[str, Callable[[], object]] = {"(a) GRUModule [8, 33] + SliceSampler    ": step_a}
    net_c = RecurrentGRUEncoder(obs_dim=OBS, action_dim=ACT, hidden=HIDDEN, latent_dim=LATENT)
    for burn_in, targets in BLOCKS:
        sampler = BlockSampler(burn_in=burn_in, targets=targets)
        rb_c = ReplayBuffer(
            storage=LazyTensorStorage(data.numel(), ndim=2),
            sampler=sampler,
            batch_size=256 // targets * sampler.block_len,
        )
        stored = _steps(data)
        stored.set(("next", keys.OBSERVATION), torch.roll(stored[keys.OBSERVATION], -1, dims=1))
        stored.set(keys.ACTION, data["action"])
        rb_c.extend(stored)

        def step_c(rb_c=rb_c, burn_in=burn_in, block_len=sampler.block_len) -> None:
            blocks = rb_c.sample().reshape(-1, block_len)
            z, h = encode_blocks(net_c, blocks, burn_in)  # 256 rows: zeta(o_t) with its graph
            rows = blocks[:, burn_in:]
            with torch.no_grad():  # zeta(o_{t+1}): one more step on the stored next obs
                z_next, _ = net_c(rows["next", keys.OBSERVATION], rows[keys.ACTION], h)
            (z.sum() + z_next.square().sum()).backward()

        fns[
            f"(c) recurrent, blocks {burn_in}+{targets:<2d} [{256 // targets}, {sampler.block_len}]"
        ] = step_c
    for h in histories:
        win = history_from_trajectory(data["obs"], data["action"], data["is_init"], history=h)
        td = TensorDict(
            {keys.HISTORY: win[:, :-1], ("next", keys.HISTORY): win[:, 1:]}, batch_size=[50, 199]
        ).flatten(0, 1)
        rb_b = ReplayBuffer(storage=LazyTensorStorage(td.numel()), batch_size=256)
        rb_b.extend(td)
        zeta_b = make_encoder(OBS, ACT, hidden=HIDDEN, latent_dim=LATENT)

        def step_b(rb_b: ReplayBuffer = rb_b, zeta_b: WindowEncoder = zeta_b) -> None:
            _, s_t, s_next = zeta_b.replay(rb_b.sample())  # zeta(o_{t+1}) without its graph
            (s_t.sum() + s_next.square().sum()).backward()

        fns[f"(b) window H={h:<3d} [256] x 2, i.i.d. sample"] = step_b
    print("(ms per batch, min / median)")
    print_interleaved(fns, rounds=30, scale=1.0)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--fit-steps", type=int, default=800)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--histories", type=int, nargs="+", default=[2, 4, 8, 16, 32])
    parser.add_argument("--skip-effect", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.manual_seed(0)  # a script's main may seed; the library never does
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    bench_acting(args.histories)
    bench_training(args.histories)
    if not args.skip_effect:
        bench_effect(args.noise, args.fit_steps, args.histories, list(range(args.seeds)))


if __name__ == "__main__":
    main()
