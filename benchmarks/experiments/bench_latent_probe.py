"""What the RL losses read carries of the clean observation: a linear probe of a trained
agent's features on held-out episodes.

    python benchmarks/experiments/bench_latent_probe.py --steps 2000 runs/<exp>/<run> ...
    python benchmarks/experiments/bench_latent_probe.py --untrained runs/<exp>/<run>

For each run (its newest checkpoint; ``--untrained``: the same agent freshly built, the check
that the probe can fail), deterministic episodes on an env seed no run trains on, and per
feature set the unexplained fraction ``1 - R^2`` of the clean observation from the best
affine map of the features (``cadiff_torchrl.metrics.information.unexplained_fraction``),
averaged over the observation's dimensions, and its ratio to the noisy observation's own
(below 1: the features carry clean signal the observation alone does not):

- ``noisy``: the perturbed observation; ``theta``: a denoiser's output before zeta, where
  the run has one; ``latent``: zeta's latent, what the actor and the critic read;
  ``latent+noisy``: both together.

The episodes follow each agent's own policy, so two runs are scored on different state
distributions: compare the ratios, not the raw fractions. One JSON line per run (``--out``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from benchmarks.experiments.latent_data import load
from cadiff_torchrl import keys
from cadiff_torchrl.metrics.information import unexplained_fraction
from recipes.builders import build_env
from recipes.sac_cadiff import Trainer

PROBE_SEED = 12345  # the held-out env seed (as bench_latent_denoising's episodes)


@torch.no_grad()
def features(trainer: Trainer, steps: int) -> dict[str, torch.Tensor]:
    """At least ``steps`` steps of whole deterministic episodes: each feature set, flat."""
    agent, cfg = trainer.agent, trainer.cfg
    env = build_env(cfg, trainer.stats, agent.env_transforms(), seed=PROBE_SEED)
    names = {"noisy": keys.OBSERVATION, "clean": keys.OBSERVATION_CLEAN, "latent": keys.LATENT}
    names["theta"] = keys.STATE_DENOISED
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in names}
    total = 0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while total < steps:
            td = env.rollout(cfg.eval.max_steps, agent.policy(), break_when_any_done=True)
            total += td.shape[0]
            for name, key in names.items():
                if key in td:
                    rows[name].append(td[key].reshape(td.shape[0], -1).float())
    env.close()
    out = {k: torch.cat(v) for k, v in rows.items() if v}
    if "latent" not in out:
        raise ValueError(f"{cfg.logger.exp_name}: expected a run with an encoder (zeta's latent)")
    out["latent+noisy"] = torch.cat([out["latent"], out["noisy"]], -1)
    return out


def probe(data: dict[str, torch.Tensor]) -> dict[str, float]:
    """Each feature set's mean unexplained fraction of the clean observation, and its ratio
    to the noisy observation's."""
    clean = data["clean"]
    fraction = {
        name: float(unexplained_fraction(x, clean).mean())
        for name, x in data.items()
        if name != "clean"
    }
    base = fraction["noisy"]
    return {**fraction, **{f"{k}_ratio": v / base for k, v in fraction.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run folders with a checkpoint")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--untrained", action="store_true", help="a fresh agent of each run")
    parser.add_argument("--out", type=Path, default=None, help="append one JSON line per run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        trainer = load(run, args.untrained)
        data = features(trainer, args.steps)
        row = {
            "run": run.name,
            "frames": 0 if args.untrained else int(trainer.frames),
            "steps": int(data["noisy"].shape[0]),
            **probe(data),
        }
        print(json.dumps(row), flush=True)
        if args.out is not None:
            with args.out.open("a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
