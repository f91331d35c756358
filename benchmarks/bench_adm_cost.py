"""Cost of the ADM: ADMLoss fwd+bwd vs the recipe's SAC, denoise latency, FLOPs.

Usage: python benchmarks/bench_adm_cost.py [--threads 1] [--repeats 50] [--x-dim 10]

Measured in one run: ADMLoss forward+backward at batch 256 (MLP and U-Net) beside the
recipe's SAC (``kit.recipe_trainer("sac")``: Hopper-P, TorchRL ``SACLoss``, 2x256 actor and
twin critics) forward+backward at batch 256; one ``denoise`` call at batch 1 and 256 for
1, 2, 5, 10 DDIM steps; FLOPs (``kit.count_flops``) per denoise call and per update at
batch 64. Times: median ms of ``repeats`` calls (``kit.time_ms``).
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import nn

from benchmarks.kit import count_flops, header_line, losses_backward, recipe_trainer, time_ms
from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.objectives.adm import ADMLoss

ACT = 3
PAPER_THETA_GFLOPS = 3.34


def make_net(kind: str, x_dim: int) -> nn.Module:
    g = x_dim + ACT
    if kind == "mlp":
        return ResidualMLPScoreNet(x_dim=x_dim, guidance_dim=g)
    return UNet1DScoreNet(x_dim=x_dim, guidance_dim=g)


def adm_batch(x_dim: int, batch: int) -> TensorDict:
    return TensorDict(
        {
            "latent": torch.randn(batch, x_dim),
            "prev_state_denoised": torch.randn(batch, x_dim),
            "prev_action": torch.randn(batch, ACT),
        },
        [batch],
    )


def fwd_bwd(loss: nn.Module, data: TensorDict) -> Callable[[], None]:
    params = list(loss.parameters())

    def step() -> None:
        out = loss(data)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        total.backward()
        for p in params:
            p.grad = None

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--x-dim", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(header_line(x_dim=args.x_dim, guidance_dim=args.x_dim + ACT))
    with tempfile.TemporaryDirectory() as log_dir:
        sac = recipe_trainer("sac", log_dir=log_dir, batch=256)
        t_sac = time_ms(lambda: losses_backward(sac), repeats=args.repeats).median
    print(f"\nrecipe SAC losses fwd+bwd, batch 256 (Hopper-P, 2x256 MLPs): {t_sac:8.2f} ms")

    sched = NoiseSchedule()
    for kind in ("mlp", "unet"):
        net = make_net(kind, args.x_dim)
        n_params = sum(p.numel() for p in net.parameters())
        den = AsyncDiffusionDenoiser(network=net, schedule=sched, delta="auto", noise_std=0.5)
        loss = ADMLoss(den)
        t_adm = time_ms(fwd_bwd(loss, adm_batch(args.x_dim, 256)), repeats=args.repeats).median
        print(f"\n[{kind}] {n_params} params, delta={den.delta}")
        print(
            f"  ADMLoss fwd+bwd, batch 256: {t_adm:8.2f} ms  "
            f"(ratio to the recipe's SAC {t_adm / t_sac:.2f}; target <= 1)"
        )
        for batch in (1, 256):
            x, g = den.read_inputs(adm_batch(args.x_dim, batch))
            row = []
            for steps in (1, 2, 5, 10):
                den.num_sampling_steps = steps
                t = time_ms(lambda d=den, x=x, g=g: d.denoise(x, g), repeats=args.repeats)
                row.append(f"S={steps}: {t.median * 1e3:8.1f} us")
            print(f"  denoise latency batch {batch:3d}: " + " | ".join(row))
        den.num_sampling_steps = 2
        x64, g64 = den.read_inputs(adm_batch(args.x_dim, 64))
        f_call = count_flops(lambda d=den, x=x64, g=g64: d.denoise(x, g))
        f_loss = count_flops(fwd_bwd(loss, adm_batch(args.x_dim, 64)))
        f_update = f_loss + 2 * f_call  # ADMLoss + s_hat_t, s_hat_{t+1} denoise calls
        x1, g1 = den.read_inputs(adm_batch(args.x_dim, 1))
        f_one = count_flops(lambda d=den, x=x1, g=g1: d.denoise(x, g))
        print(f"  FLOPs per denoise call (S=2): batch 1 {f_one:,} | batch 64 {f_call:,}")
        print(
            f"  FLOPs per update at batch 64: ADMLoss fwd+bwd {f_loss / 1e9:.4f} G + 2 denoise "
            f"calls = {f_update / 1e9:.4f} GFLOPs (target <= {PAPER_THETA_GFLOPS / 5:.3f}, "
            f"paper {PAPER_THETA_GFLOPS})"
        )


if __name__ == "__main__":
    main()
