"""What a campaign costs: training frames/s of each (task, method) of an experiment's grid,
measured here, and the CPU-hours its runs need.

    python benchmarks/campaign_plan.py                                  # tier 1
    python benchmarks/campaign_plan.py --tasks HopperBulletEnv-v0 --frames 500

Each (task, method) is the experiment's own config (composed by hydra as the sweep composes
it), run for ``--warmup`` random frames and then ``--frames`` training frames (one update per
frame, no evaluation, one torch thread); the rate is taken over the training frames. A run's
CPU-hours are ``collector.total_frames / rate`` (its evaluations not included); the grid's
runs at a time (two on this machine's two cores) divide the wall-clock hours. Measure with
as many processes busy as the campaign keeps: the rates are what the campaign gets.
"""

from __future__ import annotations

import argparse

import torch
from throughput import config_fps

from benchmarks import kit
from recipes.config import compose, grid


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--experiment", default="campaign_tier1")
    parser.add_argument("--tasks", default=None, help="comma-separated env ids (default: all)")
    parser.add_argument("--methods", default=None, help="comma-separated (default: all)")
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time")
    args = parser.parse_args()
    torch.set_num_threads(1)
    axes = grid(args.experiment)
    tasks = args.tasks.split(",") if args.tasks else axes["env.name"]
    methods = args.methods.split(",") if args.methods else axes["+method"]
    seeds = len(axes.get("seed", ["0"]))
    print(
        kit.header_line("cpu", experiment=args.experiment, warmup=args.warmup, frames=args.frames)
    )
    print("| task | method | training frames/s | CPU-hours per run | runs | CPU-hours |")
    print("|---|---|---|---|---|---|")
    total = 0.0
    for task in tasks:
        for method in methods:
            overrides = [f"+method={method}", f"env.name={task}"]
            cfg = compose([f"+experiment={args.experiment}", *overrides])
            fps = config_fps(cfg, warmup=args.warmup, frames=args.frames)
            hours = cfg.collector.total_frames / fps / 3600
            total += seeds * hours
            print(
                f"| {task} | {method} | {fps:.1f} | {hours:.2f} | {seeds} | {seeds * hours:.1f} |"
            )
    print(
        f"\nCPU-hours of these runs: {total:.1f}; wall-clock at {args.parallel} at a time: "
        f"{total / args.parallel:.1f} h (evaluations not included)"
    )


if __name__ == "__main__":
    main()
