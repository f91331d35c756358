"""Denoising quality: MSE(denoised, clean) / MSE(perturbed, clean) on synthetic manifold data.

Usage:
    python benchmarks/experiments/bench_denoising_quality.py [--steps 600] [--threads 1] [--sizes]

Data: trajectories on a closed curve ``x0 = [cos t, sin t, cos 2t, sin 2t] W`` embedded in
12 dims (unit per-dim scale), ``t_{i+1} = t_i + a_i``, ``a_i ~ U(-0.3, 0.3)``; the ADM's
guidance is the previous point's ``(cos t, sin t)`` (noise std 0.1) and ``a``. Models
train on perturbed samples only. Methods: identity; an exponential moving average over
the trajectory (best smoothing factor of a grid, a generous baseline); DMBP-style plain
diffusion (``ADMLoss(asynchronous=False)``, sampled from ``delta``); ADM with the residual
MLP and with the 1-D U-Net. ``delta = "auto"`` everywhere. ``--sizes`` adds the
quality-per-FLOP sweep over network sizes and sampling steps used to pick the defaults.
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from benchmarks.kit import count_flops
from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.objectives.adm import ADMLoss

X_DIM, G_DIM, T_LEN = 12, 3, 50


def embedding() -> Tensor:
    basis = torch.linalg.qr(torch.randn(X_DIM, 4, generator=torch.Generator().manual_seed(0)))[0]
    return basis.T * math.sqrt(X_DIM / 2)


def trajectories(n: int, t_len: int, std: float, gen: torch.Generator) -> dict[str, Tensor]:
    """``n`` trajectories of ``t_len`` steps: clean, perturbed, guidance, all ``(n, t_len, .)``."""
    a = (torch.rand(n, t_len, generator=gen) - 0.5) * 0.6
    t = torch.rand(n, 1, generator=gen) * 2 * math.pi + torch.cumsum(a, dim=1)
    x0 = torch.stack([t.cos(), t.sin(), (2 * t).cos(), (2 * t).sin()], -1) @ embedding()
    t_prev = t - a
    prev = torch.stack([t_prev.cos(), t_prev.sin()], -1)
    prev = prev + 0.1 * torch.randn(prev.shape, generator=gen)
    x = x0 + std * torch.randn(x0.shape, generator=gen)
    return {"clean": x0, "x": x, "guidance": torch.cat([prev, a.unsqueeze(-1)], -1)}


def as_td(d: dict[str, Tensor]) -> TensorDict:
    g = d["guidance"]
    return TensorDict(
        {"latent": d["x"], "prev_state_denoised": g[..., :2], "prev_action": g[..., 2:]},
        list(d["x"].shape[:-1]),
    )


def ema(x: Tensor, beta: float) -> Tensor:
    out, acc = torch.empty_like(x), x[:, 0]
    for i in range(x.shape[1]):
        acc = beta * acc + (1 - beta) * x[:, i]
        out[:, i] = acc
    return out


def train(
    net: nn.Module, *, std: float, asynchronous: bool, steps: int, adm_options: dict | None = None
) -> tuple[object, float]:
    gen = torch.Generator().manual_seed(1)
    den = AsyncDiffusionDenoiser(
        network=net, schedule=NoiseSchedule(), delta="auto", noise_std=std, num_sampling_steps=2
    )
    loss_fn = ADMLoss(den, asynchronous=asynchronous, generator=gen, **(adm_options or {}))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    start = time.perf_counter()
    for _ in range(steps):
        batch = as_td(trajectories(256, 1, std, gen)).reshape(-1)  # perturbed samples only
        loss = loss_fn(batch)["loss_adm"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return den, time.perf_counter() - start


def mse(a: Tensor, b: Tensor) -> float:
    return (a - b).pow(2).mean().item()


def denoised_ratio(den, test: dict[str, Tensor], base: float) -> float:
    with torch.no_grad():
        out = den(as_td(test))["state_denoised"]
    return mse(out, test["clean"]) / base


def update_flops(den) -> int:
    """FLOPs of one ADMLoss fwd+bwd at batch 64 plus two denoise calls (one update)."""
    td = as_td(trajectories(64, 1, 0.5, torch.Generator().manual_seed(0))).reshape(-1)

    def update() -> None:
        ADMLoss(den)(td)["loss_adm"].backward()
        with torch.no_grad():
            den(td.clone())
            den(td.clone())

    flops = count_flops(update)
    den.network.zero_grad()
    return flops


def quality_table(steps: int, adm_options: dict | None = None) -> None:
    print(
        f"\nratio = MSE(denoised, clean) / MSE(perturbed, clean); {steps} training steps, "
        "batch 256, Adam 1e-3, DDIM 2 steps from delta=auto"
    )
    print(f"{'method':28s} {'std 0.1':>10s} {'std 0.5':>10s} {'std 1.0':>10s}   train s")
    rows: dict[str, list[str]] = {}
    for std in (0.1, 0.5, 1.0):
        test = trajectories(200, T_LEN, std, torch.Generator().manual_seed(99))
        base = mse(test["x"], test["clean"])
        rows.setdefault("identity", []).append(f"{1.0:10.3f}")
        best = min((mse(ema(test["x"], b), test["clean"]) / base, b) for b in (0.2, 0.4, 0.6, 0.8))
        rows.setdefault("EMA (best beta)", []).append(f"{best[0]:7.3f}@{best[1]:.1f}")
        for name, make, asyn in (
            (
                "DMBP-style plain (MLP)",
                lambda: ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=G_DIM),
                False,
            ),
            (
                "ADM MLP (default)",
                lambda: ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=G_DIM),
                True,
            ),
            ("ADM U-Net (8, 16)", lambda: UNet1DScoreNet(x_dim=X_DIM, guidance_dim=G_DIM), True),
        ):
            torch.manual_seed(0)
            options = adm_options if asyn else None  # the DMBP row keeps the plain objective
            den, secs = train(make(), std=std, asynchronous=asyn, steps=steps, adm_options=options)
            rows.setdefault(name, []).append(f"{denoised_ratio(den, test, base):10.3f}")
            rows.setdefault(name + " s", []).append(f"{secs:.0f}")
    for name, vals in rows.items():
        if name.endswith(" s"):
            continue
        secs = "/".join(rows.get(name + " s", []))
        print(f"{name:28s} {' '.join(vals)}   {secs}")


def size_sweep(steps: int) -> None:
    print(
        f"\nquality per FLOP at std 0.5 ({steps} steps): ratio for DDIM S = 1, 2, 5; "
        "GFLOPs per update at batch 64 (ADMLoss fwd+bwd + 2 denoise calls, S=2)"
    )
    std = 0.5
    test = trajectories(200, T_LEN, std, torch.Generator().manual_seed(99))
    base = mse(test["x"], test["clean"])
    configs = [
        (
            "MLP hidden 32",
            lambda: ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=G_DIM, hidden_dim=32),
        ),
        (
            "MLP hidden 64",
            lambda: ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=G_DIM, hidden_dim=64),
        ),
        (
            "MLP hidden 128",
            lambda: ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=G_DIM, hidden_dim=128),
        ),
        (
            "U-Net (8, 16)",
            lambda: UNet1DScoreNet(x_dim=X_DIM, guidance_dim=G_DIM, channels=(8, 16)),
        ),
        (
            "U-Net (16, 32)",
            lambda: UNet1DScoreNet(x_dim=X_DIM, guidance_dim=G_DIM, channels=(16, 32)),
        ),
    ]
    for name, make in configs:
        torch.manual_seed(0)
        den, secs = train(make(), std=std, asynchronous=True, steps=steps)
        ratios = []
        for s in (1, 2, 5):
            den.num_sampling_steps = s
            ratios.append(f"{denoised_ratio(den, test, base):.3f}")
        den.num_sampling_steps = 2
        gflops = update_flops(den) / 1e9
        print(
            f"  {name:16s} ratio S=1,2,5: {', '.join(ratios)} | {gflops:.4f} GFLOPs | "
            f"train {secs:.0f} s"
        )


def delta_sweep(steps: int) -> None:
    sched = NoiseSchedule()
    print(f"\ndelta sweep at std 0.5 (ADM MLP, {steps} steps); auto = {sched.delta_for_std(0.5)}")
    test = trajectories(200, T_LEN, 0.5, torch.Generator().manual_seed(99))
    base = mse(test["x"], test["clean"])
    for delta in (15, 35, 55, sched.delta_for_std(0.5), 95, 120, 200):
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(1)
        den = AsyncDiffusionDenoiser(
            network=ResidualMLPScoreNet(x_dim=X_DIM, guidance_dim=G_DIM),
            schedule=sched,
            delta=delta,
            num_sampling_steps=2,
        )
        loss_fn, opt = ADMLoss(den, generator=gen), torch.optim.Adam(den.network.parameters(), 1e-3)
        for _ in range(steps):
            loss = loss_fn(as_td(trajectories(256, 1, 0.5, gen)).reshape(-1))["loss_adm"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        print(f"  delta {delta:3d}: ratio {denoised_ratio(den, test, base):.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--sizes", action="store_true", help="also run the size/steps/delta sweeps")
    parser.add_argument("--k0", default="1", help='ADMLoss k0: an int or "delta"')
    parser.add_argument("--low-step-fraction", type=float, default=0.0)
    args = parser.parse_args()
    k0 = args.k0 if args.k0 == "delta" else int(args.k0)
    adm_options = {"k0": k0, "low_step_fraction": args.low_step_fraction}
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, x_dim={X_DIM}")
    print(f"ADM options: {adm_options}")
    quality_table(args.steps, adm_options)
    if args.sizes:
        size_sweep(args.steps)
        delta_sweep(args.steps)


if __name__ == "__main__":
    main()
