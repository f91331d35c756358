"""Cost of the ADM: ADMLoss fwd+bwd vs TorchRL SACLoss, denoise latency, FLOPs.

Usage: python benchmarks/bench_adm_cost.py [--threads 1] [--repeats 5] [--x-dim 10]

Measured in one run: ADMLoss forward+backward at batch 256 (MLP and U-Net) beside a
TorchRL ``SACLoss`` forward+backward (2x256 MLP actor and twin critics, obs dim 10,
action dim 3); one ``denoise`` call at batch 1 and 256 for 1, 2, 5, 10 DDIM steps;
FLOPs (``torch.utils.flop_counter``) per denoise call and per update at batch 64.
Times are the median over ``repeats`` blocks of timed iterations.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections.abc import Callable

import torch
import torchrl
from tensordict import TensorDict
from torch import nn
from torch.utils.flop_counter import FlopCounterMode
from torchrl.data import Bounded
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss

from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.objectives.adm import ADMLoss

OBS, ACT = 10, 3
PAPER_THETA_GFLOPS = 3.34


def sac_loss_and_batch(batch: int) -> tuple[SACLoss, TensorDict]:
    spec = Bounded(-torch.ones(ACT), torch.ones(ACT), (ACT,))
    actor_net = nn.Sequential(
        MLP(in_features=OBS, out_features=2 * ACT, num_cells=[256, 256]), NormalParamExtractor()
    )
    from tensordict.nn import TensorDictModule

    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
    )
    qnet = MLP(in_features=OBS + ACT, out_features=1, num_cells=[256, 256])
    qvalue = ValueOperator(qnet, in_keys=["observation", "action"])
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2)
    data = TensorDict(
        {
            "observation": torch.randn(batch, OBS),
            "action": spec.rand((batch,)),
            ("next", "done"): torch.zeros(batch, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(batch, 1, dtype=torch.bool),
            ("next", "reward"): torch.randn(batch, 1),
            ("next", "observation"): torch.randn(batch, OBS),
        },
        [batch],
    )
    return loss, data


def make_net(kind: str, x_dim: int) -> nn.Module:
    g = x_dim + ACT
    if kind == "mlp":
        return ResidualMLPScoreNet(x_dim=x_dim, guidance_dim=g)
    return UNet1DScoreNet(x_dim=x_dim, guidance_dim=g)


def adm_batch(x_dim: int, batch: int) -> TensorDict:
    return TensorDict(
        {
            "state_noisy": torch.randn(batch, x_dim),
            "prev_state_denoised": torch.randn(batch, x_dim),
            "prev_action": torch.randn(batch, ACT),
        },
        [batch],
    )


def timeit(fn: Callable[[], object], repeats: int, min_time: float = 0.2) -> float:
    """Median seconds per call over ``repeats`` blocks of ~``min_time`` seconds."""
    fn()
    n = 1
    while True:
        start = time.perf_counter()
        for _ in range(n):
            fn()
        if time.perf_counter() - start > min_time / 4 or n > 10_000:
            break
        n *= 2
    blocks = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        blocks.append((time.perf_counter() - start) / n)
    return statistics.median(blocks)


def fwd_bwd(loss: nn.Module, data: TensorDict) -> Callable[[], None]:
    params = list(loss.parameters())

    def step() -> None:
        out = loss(data)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        total.backward()
        for p in params:
            p.grad = None

    return step


def flops(fn: Callable[[], object]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--x-dim", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"torch {torch.__version__} torchrl {torchrl.__version__} {platform.processor()} "
        f"threads={torch.get_num_threads()} x_dim={args.x_dim}, guidance dim {args.x_dim + ACT}"
    )

    sac, sac_data = sac_loss_and_batch(256)
    t_sac = timeit(fwd_bwd(sac, sac_data), args.repeats)
    print(f"\nSACLoss fwd+bwd, batch 256 (2x256 MLPs, obs {OBS}): {t_sac * 1e3:8.2f} ms")

    sched = NoiseSchedule()
    for kind in ("mlp", "unet"):
        net = make_net(kind, args.x_dim)
        n_params = sum(p.numel() for p in net.parameters())
        den = AsyncDiffusionDenoiser(network=net, schedule=sched, delta="auto", noise_std=0.5)
        loss = ADMLoss(den)
        t_adm = timeit(fwd_bwd(loss, adm_batch(args.x_dim, 256)), args.repeats)
        print(f"\n[{kind}] {n_params} params, delta={den.delta}")
        print(
            f"  ADMLoss fwd+bwd, batch 256: {t_adm * 1e3:8.2f} ms  "
            f"(ratio to SACLoss {t_adm / t_sac:.2f}; target <= 1)"
        )
        for batch in (1, 256):
            x, g = den.read_inputs(adm_batch(args.x_dim, batch))
            row = []
            for steps in (1, 2, 5, 10):
                den.num_sampling_steps = steps
                t = timeit(lambda d=den, x=x, g=g: d.denoise(x, g), args.repeats, min_time=0.1)
                row.append(f"S={steps}: {t * 1e6:8.1f} us")
            print(f"  denoise latency batch {batch:3d}: " + " | ".join(row))
        den.num_sampling_steps = 2
        x64, g64 = den.read_inputs(adm_batch(args.x_dim, 64))
        f_call = flops(lambda d=den, x=x64, g=g64: d.denoise(x, g))
        f_loss = flops(fwd_bwd(loss, adm_batch(args.x_dim, 64)))
        f_update = f_loss + 2 * f_call  # ADMLoss + s_hat_t, s_hat_{t+1} denoise calls
        x1, g1 = den.read_inputs(adm_batch(args.x_dim, 1))
        f_one = flops(lambda d=den, x=x1, g=g1: d.denoise(x, g))
        print(f"  FLOPs per denoise call (S=2): batch 1 {f_one:,} | batch 64 {f_call:,}")
        print(
            f"  FLOPs per update at batch 64: ADMLoss fwd+bwd {f_loss / 1e9:.4f} G + 2 denoise "
            f"calls = {f_update / 1e9:.4f} GFLOPs (target <= {PAPER_THETA_GFLOPS / 5:.3f}, "
            f"paper {PAPER_THETA_GFLOPS})"
        )


if __name__ == "__main__":
    main()
