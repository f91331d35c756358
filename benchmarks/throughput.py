"""Recipe throughput: frames per second of training (collection + updates) per variant.

    python benchmarks/throughput.py                      # sac and cadiff, Hopper-P, default config
    python benchmarks/throughput.py --variants sac,sac_encoder,cadiff --frames 3000

Each variant runs ``recipes/sac_cadiff.py``'s ``Trainer`` alone, one after the other, on the
default config (batch 64, one update per frame), for ``--warmup`` random frames and then
``--frames`` training frames; the rate is taken over the training frames only (from the
first batch after the random warm-up to the end), no evaluation or checkpoint in between.
Prints frames/s per variant and the ratio to the first variant.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from omegaconf import OmegaConf

from benchmarks import kit
from recipes.sac_cadiff import Trainer, make_config


def training_fps(variant: str, *, preset: str, warmup: int, frames: int, overrides) -> float:
    """Frames per second after the random warm-up of one run of ``variant``."""
    name, _, algo = variant.partition("@")
    cfg = make_config(preset, [f"variant={name}", f"algo={algo or 'sac'}", *overrides])
    return config_fps(cfg, warmup=warmup, frames=frames)


def config_fps(cfg, *, warmup: int, frames: int) -> float:
    """Frames per second of ``cfg``'s run after ``warmup`` random frames, over ``frames``
    training frames (no evaluation, no checkpoint, in a temporary folder)."""
    with tempfile.TemporaryDirectory() as log_dir:
        cfg = OmegaConf.merge(
            cfg,
            OmegaConf.from_dotlist(
                [
                    f"collector.init_random_frames={warmup}",
                    f"collector.total_frames={warmup + frames}",
                    f"eval.every_frames={10 * (warmup + frames)}",
                    "checkpoint.every_frames=0",
                    "collector.reseed_every_frames=0",
                    "logger.progress_bar=false",
                    f"logger.log_dir={log_dir}",
                    "logger.exp_name=fps",
                    "resume=null",
                ]
            ),
        )
        trainer = Trainer(cfg)
        marks: list[tuple[float, int]] = []
        after_batch = trainer._after_batch

        def timed(data, metrics):  # the clock starts at the first batch with updates
            after_batch(data, metrics)
            if trainer.frames > warmup and not marks:
                marks.append((time.perf_counter(), trainer.frames))

        trainer._after_batch = timed
        trainer.run()
        start, start_frames = marks[0]
        return (trainer.frames - start_frames) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", default="sac,cadiff")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("overrides", nargs="*", help="recipe config overrides")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(kit.header_line("cpu", preset=args.preset, warmup=args.warmup, frames=args.frames))
    rates = {
        v: training_fps(
            v, preset=args.preset, warmup=args.warmup, frames=args.frames, overrides=args.overrides
        )
        for v in args.variants.split(",")
    }
    first = next(iter(rates.values()))
    print("| variant | training frames/s | x first |\n|---|---|---|")
    for v, r in rates.items():
        print(f"| {v} | {r:.1f} | {r / first:.2f} |")


if __name__ == "__main__":
    main()
