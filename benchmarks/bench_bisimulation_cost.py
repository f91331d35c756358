"""Forward+backward time and FLOPs of the bisimulation losses beside TorchRL's SACLoss.

Run: ``python benchmarks/bench_bisimulation_cost.py [--batch 256] [--repeats 20]``.
Prints measured numbers only (median and min wall time over ``repeats`` after warm-up, FLOPs of one
forward+backward from ``torch.utils.flop_counter``). Shapes follow Hopper-P (obs 9, action 3)
with a 16-d latent and an 8-step history window.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.utils.flop_counter import FlopCounterMode
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss

from cadiff_torchrl import keys
from cadiff_torchrl.objectives.bisimulation import BisimulationLoss
from cadiff_torchrl.objectives.dbc import DBCBisimulationLoss, GaussianTransitionModel

OBS, ACT, LATENT, HISTORY = 9, 3, 16, 8


def _encoder() -> tuple[TensorDictModule, str]:
    try:
        from cadiff_torchrl.bisim.encoder import make_encoder

        return make_encoder(OBS, ACT, hidden=64, latent_dim=LATENT), "WindowGRUEncoder (H=8)"
    except ImportError:
        net = nn.Sequential(nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, LATENT))
        return TensorDictModule(net, [keys.OBSERVATION], [keys.STATE_NOISY]), "MLP stand-in"


def _denoisers(sampler: str) -> tuple[list[TensorDictModule], str]:
    x_keys = [((keys.NEXT, keys.STATE_NOISY), keys.STATE, LATENT)]
    x_keys.append(((keys.NEXT, keys.REWARD), keys.REWARD_DENOISED, 1))
    try:
        from cadiff_torchrl.diffusion.denoiser import AsyncDiffusionDenoiser
        from cadiff_torchrl.diffusion.networks import ResidualMLPScoreNet
        from cadiff_torchrl.diffusion.schedule import NoiseSchedule
    except ImportError:
        mods = [
            TensorDictModule(_StandIn(dim), [x, keys.PREV_STATE, keys.PREV_ACTION], [out])
            for x, out, dim in x_keys
        ]
        return mods, "STAND-IN MLP denoisers (AsyncDiffusionDenoiser not importable)"
    schedule = NoiseSchedule(num_steps=500)
    mods = []
    for x, out, dim in x_keys:
        net = ResidualMLPScoreNet(x_dim=dim, guidance_dim=LATENT + ACT)
        nn.init.normal_(net.out.weight, std=0.01)
        mods.append(
            AsyncDiffusionDenoiser(
                network=net,
                schedule=schedule,
                in_key=x,
                out_key=out,
                delta=2,
                sampler=sampler,  # type: ignore[arg-type]
                num_sampling_steps=2,
                generator=torch.Generator().manual_seed(dim),
            )
        )
    return mods, f"AsyncDiffusionDenoiser (ResidualMLP 128x2, K=500, delta=2, {sampler}, 2 steps)"


class _StandIn(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim + LATENT + ACT, 128), nn.SiLU(), nn.Linear(128, dim))

    def forward(self, x: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return x + self.net(torch.cat([x, s, a], -1))


def _encoder_input(batch: int, encoder_key: str, g: torch.Generator) -> torch.Tensor:
    if encoder_key != keys.HISTORY:
        return torch.randn(batch, OBS, generator=g)
    window = torch.randn(batch, HISTORY, OBS + ACT + 1, generator=g)
    window[..., -1] = 1.0  # validity flag: full windows
    return window


def _batch(batch: int, encoder_key: str) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            encoder_key: _encoder_input(batch, encoder_key, g),
            keys.OBSERVATION: torch.randn(batch, LATENT, generator=g),
            keys.STATE: torch.randn(batch, LATENT, generator=g),
            keys.ACTION: torch.rand(batch, ACT, generator=g) * 2 - 1,
            keys.NEXT: {
                encoder_key: _encoder_input(batch, encoder_key, g),
                keys.OBSERVATION: torch.randn(batch, LATENT, generator=g),
                keys.STATE_NOISY: torch.randn(batch, LATENT, generator=g),
                keys.REWARD: torch.randn(batch, 1, generator=g),
                keys.DONE: torch.zeros(batch, 1, dtype=torch.bool),
                keys.TERMINATED: torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        batch_size=[batch],
    )


def _sac_loss() -> SACLoss:
    actor_net = nn.Sequential(
        MLP(in_features=LATENT, out_features=2 * ACT, num_cells=[256, 256]),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, [keys.OBSERVATION], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    qnet = ValueOperator(
        MLP(in_features=LATENT + ACT, out_features=1, num_cells=[256, 256]),
        in_keys=[keys.OBSERVATION, keys.ACTION],
    )
    return SACLoss(actor, qnet, num_qvalue_nets=2, target_entropy=-float(ACT))


def _step(loss: nn.Module, td: TensorDict) -> Callable[[], None]:
    def run() -> None:
        out = loss(td)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        total.backward()
        loss.zero_grad(set_to_none=True)

    return run


class _NoModuleTracker:
    """Counts everything under "Global": TorchRL's TensorDictParams modules break the
    default module tracker (they refuse ``bool()``)."""

    parents = frozenset({"Global"})

    def __enter__(self) -> _NoModuleTracker:
        return self

    def __exit__(self, *args: object) -> None:
        return None


def _flop_counter() -> FlopCounterMode:
    counter = FlopCounterMode(display=False)
    counter.mod_tracker = _NoModuleTracker()  # type: ignore[assignment]
    return counter


def _measure(fn: Callable[[], None], repeats: int) -> tuple[float, float, float, float]:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    counter = _flop_counter()
    with counter:
        fn()
    q = statistics.quantiles(times, n=4)
    gflop = counter.get_total_flops() / 1e9
    return 1e3 * statistics.median(times), 1e3 * min(times), 1e3 * (q[2] - q[0]), gflop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.manual_seed(0)
    encoder, enc_name = _encoder()
    td = _batch(args.batch, encoder.in_keys[0])
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, batch={args.batch}")
    print(f"encoder: {enc_name}")
    cases: list[tuple[str, nn.Module]] = []
    for sampler, samples in (("ddim", 1), ("ddpm", 1), ("ddpm", 4)):
        denoisers, den_name = _denoisers(sampler)
        loss = BisimulationLoss(encoder, *denoisers, c_r=0.4, c_s=0.5, num_samples=samples)
        cases.append((f"BisimulationLoss M={samples} [{den_name}]", loss))
    transition = GaussianTransitionModel(latent_dim=LATENT, action_dim=ACT)
    dbc = DBCBisimulationLoss(
        encoder, transition, nn.Linear(LATENT, 1), gamma=0.99, generator=torch.Generator()
    )
    cases.append(("DBCBisimulationLoss (transition MLP 200)", dbc))
    cases.append(("TorchRL SACLoss (actor/2 Q MLP 256x2, on the 16-d latent)", _sac_loss()))
    print("fwd+bwd wall ms: median, min (robust to CPU contention), IQR; GFLOP of one fwd+bwd")
    print(f"{'loss':<100} {'median':>8} {'min':>8} {'IQR':>8} {'GFLOP':>8}")
    for name, loss in cases:
        ms, best, iqr, gflop = _measure(_step(loss, td), args.repeats)
        print(f"{name:<100} {ms:>8.2f} {best:>8.2f} {iqr:>8.2f} {gflop:>8.3f}")


if __name__ == "__main__":
    main()
