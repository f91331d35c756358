"""TD3 behind the recipe's front-end learns Pendulum-P (slow): after 9k frames it beats a
uniformly random policy on the same evaluation episodes by a wide margin.

Measured (seed 0, docs/recipe.md): the recurrent front-end (``sac_encoder``) on TD3 reaches
-389 after 12k frames (random: -1,193). Not asserted, because not yet true: CrossQ with the
front-end stays at random's level on Pendulum-P after 12k frames (-1,426; -1,305 with lr
1e-3), and no memoryless baseline (SAC, TD3, CrossQ) beats random on Pendulum-P, where the
hidden velocity decides the action.
"""

from __future__ import annotations

import pytest
import torch

from cadiff_torchrl import keys
from recipes.sac_cadiff import Trainer, make_config

#: how far above the random policy's mean return the final evaluation must be
MARGIN = 300.0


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
def test_td3_behind_the_recurrent_front_end_learns_pendulum_p(tmp_path):
    frames = 9000
    cfg = make_config(
        "pendulum",
        [
            "variant=sac_encoder",
            "algo=td3",
            f"collector.total_frames={frames}",
            f"eval.every_frames={frames}",
            "checkpoint.every_frames=0",
            "logger.progress_bar=false",
            f"logger.log_dir={tmp_path}",
        ],
    )
    trainer = Trainer(cfg)
    summary = trainer.run()
    baseline = random_return(trainer, cfg.eval.episodes)
    final = summary["eval/return_clean"]
    assert final > baseline + MARGIN, (final, baseline)
