"""TD3 and CrossQ behind the recipe learn (slow): each beats a uniformly random policy on the
same evaluation episodes, with the recurrent front-end on Pendulum-P and as a plain baseline.

A plain (memoryless) baseline cannot beat random on Pendulum-P, where the hidden velocity
decides the action (plain SAC ends at -1,180 after 24k frames, random -1,193: README);
plain TD3 and CrossQ are therefore checked on the fully observed task.
"""

from __future__ import annotations

import pytest
import torch

from cadiff_torchrl import keys
from recipes.sac_cadiff import Trainer, make_config

#: (variant, env.pomdp, frames): the front-end with its recurrent encoder on Pendulum-P, and
#: the plain baseline on the fully observed Pendulum.
RUNS = [("sac_encoder", "P", 9000), ("sac", "null", 5000)]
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
@pytest.mark.parametrize("algo", ["td3", "crossq"])
@pytest.mark.parametrize(("variant", "pomdp", "frames"), RUNS)
def test_other_torchrl_losses_learn_pendulum(tmp_path, algo, variant, pomdp, frames):
    cfg = make_config(
        "pendulum",
        [
            f"variant={variant}",
            f"algo={algo}",
            f"env.pomdp={pomdp}",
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
    assert summary["eval/return_clean"] > baseline + MARGIN, (summary["eval/return_clean"], baseline)
