"""Per-step cost of the perturbation on HopperBulletEnv-v0-P: fused vs separate transforms.

Rows, all measured in the same run, interleaved (``kit.interleaved``), best of ``repeats``:
the bare ``GymEnv``; TorchRL's ``TransformedEnv`` with an empty ``Compose`` (the floor any
transform pays); the separate transforms (mask, clean copies, observation and reward noise);
the fused :class:`~cadiff_torchrl.Perturbation` that ``make_env`` uses; ``make_env``'s whole
stack (float32, Perturbation, ``RewardSum``, ``StepCounter``). Then the same with
``num_envs`` workers in a ``ParallelEnv``: bare workers against workers that perturb.

Usage: python benchmarks/bench_transforms.py [--steps 5000] [--repeats 3] [--num-envs 8]
"""

from __future__ import annotations

import argparse

import pybullet_envs_gymnasium  # noqa: F401
import torch
from torchrl.envs import Compose, GymEnv, ParallelEnv, TransformedEnv

from benchmarks.kit import header_line, interleaved
from cadiff_torchrl import (
    CleanCopy,
    GaussianNoise,
    ObservationMask,
    Perturbation,
    make_env,
)

ENV_ID, NOISE = "HopperBulletEnv-v0", 0.5


def bare_env() -> GymEnv:

    return GymEnv(ENV_ID)


def separate_env() -> TransformedEnv:
    return TransformedEnv(
        bare_env(),
        Compose(
            ObservationMask.pomdp(ENV_ID, "P"),
            CleanCopy(),
            GaussianNoise(NOISE),
            GaussianNoise(NOISE, in_keys=("reward",)),
        ),
    )


def fused_env() -> TransformedEnv:
    perturbation = Perturbation.pomdp(ENV_ID, "P", obs_std=NOISE, reward_std=NOISE)
    return TransformedEnv(bare_env(), perturbation)


def seeded_rollout(env, steps: int):
    """One random rollout of ``steps`` steps from the same seed (the same work every round)."""

    def run() -> None:
        env.set_seed(0)
        torch.manual_seed(0)
        env.rollout(steps, break_when_any_done=False)

    return run


def report(title: str, steps: int, timing: dict, base: str, floor: str | None) -> dict:
    per_step = {name: t.min / steps * 1e3 for name, t in timing.items()}  # µs
    print(f"\n{title}")
    for name, us in per_step.items():
        line = f"{name:>28}: {us:8.1f} µs/step  {us / per_step[base] - 1:+7.1%} vs {base}"
        if floor is not None:
            line += f"  {us / per_step[floor] - 1:+7.1%} vs {floor}"
        print(line)
    return per_step


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--num-envs", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(header_line(env=f"{ENV_ID}-P", noise=NOISE, timing=f"best of {args.repeats} rounds"))
    envs = {
        "GymEnv alone": bare_env(),
        "empty TransformedEnv": TransformedEnv(bare_env(), Compose()),
        "separate transforms": separate_env(),
        "fused Perturbation": fused_env(),
        "make_env stack": make_env(ENV_ID, pomdp="P", obs_noise=NOISE, reward_noise=NOISE),
    }
    fns = {name: seeded_rollout(env, args.steps) for name, env in envs.items()}
    single = report(
        f"one env, {args.steps} random steps",
        args.steps,
        interleaved(fns, rounds=args.repeats),
        "GymEnv alone",
        "empty TransformedEnv",
    )
    n, batched_steps = args.num_envs, max(args.steps // args.num_envs, 50)
    batched = {
        f"ParallelEnv({n}) bare": ParallelEnv(n, bare_env),
        f"ParallelEnv({n}) + empty TransformedEnv": TransformedEnv(
            ParallelEnv(n, bare_env), Compose()
        ),
        f"ParallelEnv({n}) fused inside": ParallelEnv(n, fused_env),
        f"ParallelEnv({n}) fused outside": TransformedEnv(
            ParallelEnv(n, bare_env),
            Perturbation.pomdp(ENV_ID, "P", obs_std=NOISE, reward_std=NOISE),
        ),
        f"make_env(num_envs={n})": make_env(
            ENV_ID, pomdp="P", obs_noise=NOISE, reward_noise=NOISE, num_envs=n
        ),
    }
    fns = {name: seeded_rollout(env, batched_steps) for name, env in batched.items()}
    per_batch = report(
        f"{n} workers, {batched_steps} batched steps",
        batched_steps,
        interleaved(fns, rounds=args.repeats),
        f"ParallelEnv({n}) bare",
        None,
    )
    for env in batched.values():
        env.close()
    fused_over_floor = single["fused Perturbation"] / single["empty TransformedEnv"] - 1
    bare = per_batch[f"ParallelEnv({n}) bare"]
    wrapped = per_batch[f"ParallelEnv({n}) + empty TransformedEnv"]
    inside, outside = (per_batch[f"ParallelEnv({n}) fused {w}"] for w in ("inside", "outside"))
    print(
        f"\ntargets: fused over the empty wrapper {fused_over_floor:+.1%} (<= +10 %); "
        f"the perturbation's share of a {n}-worker batched step: in the workers "
        f"{1 - bare / inside:.1%}, on the batch {1 - wrapped / outside:.1%} (<= 5 %)"
    )


if __name__ == "__main__":
    main()
