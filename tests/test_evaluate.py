"""The recipe's evaluation reports the clean return as the sum of the clean rewards."""

from __future__ import annotations

from pathlib import Path

import torch
from recipe_helpers import tiny
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cadiff_torchrl import keys
from recipes.sac_cadiff import Trainer


def test_clean_return_is_the_sum_of_clean_rewards_and_differs_from_the_perturbed(
    tmp_path: Path,
):
    cfg = tiny(tmp_path, "sac", "eval.episodes=1", "eval.max_steps=40", "env.reward_noise=0.5")
    trainer = Trainer(cfg)
    report = trainer.evaluate()
    # the same episode again: evaluate() rolls out this env (seeded from the frame count)
    env = trainer.eval_env()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(cfg.eval.max_steps, trainer.agent.policy(), break_when_any_done=True)
    clean = float(td[keys.NEXT, keys.REWARD_CLEAN].sum())
    # the agent's reward is normalised; the reported perturbed return is in raw units
    perturbed = float(td[keys.NEXT, keys.REWARD].sum()) * trainer.stats.reward_scale
    assert abs(report["eval/return_clean"] - clean) < 1e-3 * abs(clean)
    assert abs(report["eval/return_perturbed"] - perturbed) < 1e-3 * abs(perturbed)
    # 40 steps of reward noise 0.5: the two returns differ by about 0.5 * sqrt(40) = 3
    assert abs(clean - perturbed) > 0.3
