"""The TorchRL losses behind the recipe learn (slow).

- Without the front-end, SAC, TD3 and CrossQ each learn fully observed, noise-free Pendulum:
  a memoryless policy can, there (on Pendulum-P the hidden velocity decides the action, so
  no memoryless baseline beats random: docs/recipe.md).
- TD3 behind the recurrent front-end learns Pendulum-P: after 9k frames it beats a uniformly
  random policy on the same evaluation episodes by a wide margin (measured, seed 0: -389
  after 12k frames; random: -1,193).

Measured values and CrossQ behind the front-end: docs/recipe.md.
"""

from __future__ import annotations

import pytest
import torch

from cadiff_torchrl import keys
from recipes.sac_cadiff import Trainer, make_config

#: how far above the random policy's mean return the final evaluation must be
MARGIN = 300.0


def run(tmp_path, frames: int, overrides: list[str]) -> tuple[float, float]:
    """The final clean return of a ``preset=pendulum`` run and a random policy's on the
    same evaluation episodes."""
    cfg = make_config(
        "pendulum",
        [
            *overrides,
            f"collector.total_frames={frames}",
            f"eval.every_frames={frames}",
            "checkpoint.every_frames=0",
            "collector.reseed_every_frames=0",
            "logger.progress_bar=false",
            f"logger.log_dir={tmp_path}",
        ],
    )
    trainer = Trainer(cfg)
    summary = trainer.run()
    return summary["eval/return_clean"], random_return(trainer, cfg.eval.episodes)


def random_return(trainer: Trainer, episodes: int) -> float:
    """Mean clean return of uniform random actions on the final evaluation's env."""
    env = trainer.eval_env()
    torch.manual_seed(0)
    returns = []
    for _ in range(episodes):
        td = env.rollout(trainer.cfg.eval.max_steps, break_when_any_done=True)
        returns.append(float(td[keys.NEXT, "episode_reward_clean"][-1].sum()))
    env.close()
    return sum(returns) / len(returns)


@pytest.mark.slow
@pytest.mark.parametrize(("algo", "frames"), [("sac", 5000), ("td3", 5000), ("crossq", 8000)])
def test_plain_baselines_learn_the_fully_observed_task(tmp_path, algo, frames):
    fully_observed = ["env.pomdp=null", "env.obs_noise=0", "env.reward_noise=0"]
    final, baseline = run(tmp_path, frames, ["variant=sac", f"algo={algo}", *fully_observed])
    assert final > baseline + MARGIN, (final, baseline)


@pytest.mark.slow
def test_td3_behind_the_recurrent_front_end_learns_pendulum_p(tmp_path):
    final, baseline = run(tmp_path, 9000, ["variant=sac_encoder", "algo=td3"])
    assert final > baseline + MARGIN, (final, baseline)
