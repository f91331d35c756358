"""Wall time of one full recipe update (sample, losses, backward, Adam, target update) per variant.

    python benchmarks/bench_update.py [--preset default] [--variants sac,dbc,dmbp,cadiff]

Every variant is built by the recipe's own ``Trainer`` on the same env, its buffer filled
with frames of its own policy, and timed in the same run, interleaved (best of
``--repeats`` medians); the ratio is to ``sac`` measured here. Acting latency is one
``policy`` call plus one env step at batch 1.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
import torchrl

from recipes.builders import build_env, storable
from recipes.sac_cadiff import Trainer, make_config


def _trainer(preset: str, variant: str, log_dir: str, extra: list[str]) -> Trainer:
    cfg = make_config(
        preset,
        [
            f"variant={variant}",
            f"logger.log_dir={log_dir}",
            "logger.progress_bar=false",
            "env.norm_frames=300",
            *extra,
        ],
    )
    trainer = Trainer(cfg)
    env = build_env(
        cfg,
        trainer.norm,
        seed=0,
        state_dim=trainer.agent.state_dim,
        action_dim=trainer.identity["action_dim"],
    )
    with torch.no_grad():
        data = env.rollout(
            max(600, cfg.buffer.batch_size * 2), trainer.agent.policy(), break_when_any_done=False
        )
    trainer.buffer.extend(storable(data))
    trainer.env = env  # kept for the acting benchmark
    return trainer


def _median_ms(fn, n: int) -> float:
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _acting_ms(trainer: Trainer, n: int) -> float:
    policy, env = trainer.agent.policy(), trainer.env
    td = env.reset()

    def step():
        nonlocal td
        with torch.no_grad():
            td = env.step_and_maybe_reset(policy(td))[1]

    return _median_ms(step, n)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="default")
    parser.add_argument("--variants", default="sac,dbc,dmbp,cadiff")
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. buffer.batch_size=256")
    args = parser.parse_args()
    torch.set_num_threads(1)
    variants = args.variants.split(",")
    with tempfile.TemporaryDirectory() as log_dir:
        trainers = {v: _trainer(args.preset, v, log_dir, args.overrides) for v in variants}
        for t in trainers.values():  # warm-up
            for _ in range(3):
                t.update()
        update = dict.fromkeys(variants, float("inf"))
        acting = dict.fromkeys(variants, float("inf"))
        for _ in range(args.repeats):
            for v, t in trainers.items():
                update[v] = min(update[v], _median_ms(t.update, args.updates))
                acting[v] = min(acting[v], _acting_ms(t, 100))
    cfg = trainers[variants[0]].cfg
    print(
        f"# full update, preset={args.preset} {' '.join(args.overrides)}: env {cfg.env.name}-"
        f"{cfg.env.pomdp}, batch {cfg.buffer.batch_size}, hidden {cfg.network.hidden}, "
        f"ADM {cfg.adm.network} hidden {cfg.adm.hidden}, {cfg.adm.sampling_steps} DDIM steps, "
        f"history {cfg.network.history}; torch {torch.__version__}, torchrl "
        f"{torchrl.__version__}, {platform.machine()}, 1 thread, best of {args.repeats} medians"
    )
    base_u, base_a = update.get("sac"), acting.get("sac")
    print(f"{'variant':>10} | update ms | x sac | act+step ms | x sac")
    for v in variants:
        ru = f"{update[v] / base_u:5.2f}" if base_u else "  -  "
        ra = f"{acting[v] / base_a:5.2f}" if base_a else "  -  "
        print(f"{v:>10} | {update[v]:9.2f} | {ru} | {acting[v]:11.3f} | {ra}")


if __name__ == "__main__":
    main()
