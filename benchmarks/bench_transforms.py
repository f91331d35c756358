"""Steps/s of a random HopperBulletEnv-v0 rollout: bare GymEnv vs mask + clean copies + noise.

Also prints TorchRL's ``TransformedEnv`` with an empty ``Compose``: its cost is paid by
any transform, ours included; the issue's <= 10 % target is relative to the bare env.

Usage: python benchmarks/bench_transforms.py [--steps 5000] [--repeats 3]
Both variants are measured in the same run, interleaved, best of ``repeats``.
"""

from __future__ import annotations

import argparse
import platform
import time

import pybullet_envs_gymnasium  # noqa: F401
import torch
import torchrl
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


def steps_per_second(env, steps: int) -> float:
    env.set_seed(0)
    torch.manual_seed(0)
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - start)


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
    best = dict.fromkeys(envs, 0.0)
    for _ in range(args.repeats):
        for name, env in envs.items():
            best[name] = max(best[name], steps_per_second(env, args.steps))
    print(
        f"# {ENV_ID}, {args.steps} random steps, best of {args.repeats}; "
        f"torch {torch.__version__}, torchrl {torchrl.__version__}, {platform.machine()}"
    )
    base = best["GymEnv alone"]
    for name, sps in best.items():
        print(f"{name:>20}: {sps:8.0f} steps/s  ({base / sps - 1:+.1%} time per step vs bare)")


if __name__ == "__main__":
    main()
