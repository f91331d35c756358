"""Steps/s of a random HopperBulletEnv-v0 rollout: bare GymEnv vs mask + clean copies + noise.

Also prints TorchRL's ``TransformedEnv`` with an empty ``Compose``: its cost is paid by
any transform, ours included; the issue's <= 10 % target is relative to the bare env.

Usage: python benchmarks/bench_transforms.py [--steps 5000] [--repeats 3]
All are measured in the same run, interleaved (``kit.interleaved``), best of ``repeats``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pybullet_envs_gymnasium  # noqa: F401
import torch
from kit import header_line, interleaved
from torchrl.envs import Compose, GymEnv, TransformedEnv

from cadiff_torchrl import CleanCopy, GaussianNoise, ObservationMask

ENV_ID = "HopperBulletEnv-v0"


def perturbed_env() -> TransformedEnv:
    return TransformedEnv(
        GymEnv(ENV_ID),
        Compose(
            ObservationMask.pomdp(ENV_ID, "P"),
            CleanCopy(),
            GaussianNoise(0.5, generator=torch.Generator().manual_seed(0)),
            GaussianNoise(0.5, in_keys=("reward",), generator=torch.Generator().manual_seed(1)),
        ),
    )


def seeded_rollout(env, steps: int):
    """One random rollout of ``steps`` steps from the same seed (the same work every round)."""

    def run() -> None:
        env.set_seed(0)
        torch.manual_seed(0)
        env.rollout(steps, break_when_any_done=False)

    return run


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    envs = {
        "GymEnv alone": GymEnv(ENV_ID),
        # TorchRL's wrapper with no transform: the floor any transform pays
        "empty TransformedEnv": TransformedEnv(GymEnv(ENV_ID), Compose()),
        "mask+clean+noise": perturbed_env(),
    }
    fns = {name: seeded_rollout(env, args.steps) for name, env in envs.items()}
    timing = interleaved(fns, rounds=args.repeats)
    best = {name: args.steps / (t.min / 1e3) for name, t in timing.items()}
    print(header_line(env=ENV_ID, steps=args.steps, timing=f"best of {args.repeats} rounds"))
    base = best["GymEnv alone"]
    for name, sps in best.items():
        print(f"{name:>20}: {sps:8.0f} steps/s  ({base / sps - 1:+.1%} time per step vs bare)")


if __name__ == "__main__":
    main()
