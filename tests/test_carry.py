"""CarryForward and the guidance it stores: acting and updating must see the same s_hat_t."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from recipe_helpers import PENDULUM, agent_and_batch, tiny
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from cadiff_torchrl import keys
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.replay import storable
from recipes.builders import build_env


def test_carry_forward_copies_step_t_into_step_t_plus_1_and_zeros_at_reset():
    env = TransformedEnv(GymEnv("Pendulum-v1"), CarryForward("action", "prev_action", shape=(1,)))
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(6)
    assert (td["prev_action"][0] == 0).all()  # reset
    torch.testing.assert_close(td["next", "prev_action"], td["action"])
    torch.testing.assert_close(td[1:]["prev_action"], td[:-1]["action"])
    assert td["action"].abs().sum() > 0  # a real, non-zero action was carried


def test_carry_forward_writes_zeros_only_where_the_source_is_absent():
    env = TransformedEnv(GymEnv("Pendulum-v1"), CarryForward("s_hat", "prev_s_hat", shape=(3,)))
    td = env.reset()
    td.set("action", torch.ones(1))
    td.set("s_hat", torch.arange(3.0))
    out = env.step(td)
    torch.testing.assert_close(out["next", "prev_s_hat"], torch.arange(3.0))
    td2 = env.reset().set("action", torch.ones(1))  # no s_hat written (a random policy)
    assert (env.step(td2)["next", "prev_s_hat"] == 0).all()


@pytest.mark.parametrize("variant", ["cadiff_latent", "no_bisim"])
def test_stored_guidance_is_the_previous_s_hat_and_the_update_recomputes_s_hat(
    tmp_path: Path, variant: str
):
    agent, _ = agent_and_batch(variant, tmp_path)  # theta with a trained-like start
    cfg = tiny(tmp_path, variant)
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=1)
    with torch.no_grad():
        td = env.rollout(30, agent.policy(), break_when_any_done=False)
    s_hat = td[keys.STATE_DENOISED]
    assert (td[keys.PREV_STATE_DENOISED][0] == 0).all()
    torch.testing.assert_close(td[1:][keys.PREV_STATE_DENOISED], s_hat[:-1])  # the previous step's
    torch.testing.assert_close(td[1:][keys.PREV_ACTION], td[:-1][keys.ACTION])
    assert s_hat[:-1].abs().sum() > 0
    # the update's s_hat_t (from the stored steps and guidance) is the acting-time one: the
    # rollout as one block from its reset, so no row lacks context
    batch = storable(td, streams=True)
    with torch.no_grad():
        _, td_t, _ = agent.frontend.causal_states(batch)
    recomputed = td_t.get(keys.STATE_DENOISED)
    burn_in = agent.encoder.burn_in
    # exactly acting's theta on the stored (float16) guidance...
    stored = td.clone()
    stored.set(keys.PREV_STATE_DENOISED, stored.get(keys.PREV_STATE_DENOISED).half().float())
    with torch.no_grad():
        acting = agent.frontend.theta(stored.exclude(keys.STATE_DENOISED))
    torch.testing.assert_close(recomputed, acting.get(keys.STATE_DENOISED)[burn_in:])
    # ...which is acting's s_hat up to that rounding
    assert (recomputed - s_hat[burn_in:]).abs().max() < 1e-3
    # and it depends on that guidance: zero it and s_hat moves
    batch.set(keys.PREV_STATE_DENOISED, torch.zeros_like(batch.get(keys.PREV_STATE_DENOISED)))
    with torch.no_grad():
        without = agent.frontend.causal_states(batch)[1].get(keys.STATE_DENOISED)
    assert (without - recomputed).abs().max() > 1e-3


def test_the_buffer_never_holds_a_clean_key(tmp_path: Path):
    agent, batch = agent_and_batch("cadiff_latent", tmp_path)
    stored = [k for k in batch.keys(True, True) if keys.is_clean_key(k)]
    assert stored == []
    cfg = tiny(tmp_path, "cadiff_latent")
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        data = env.rollout(5, agent.policy())
    # the env does produce them: storable() is what drops them
    assert keys.OBSERVATION_CLEAN in data
    assert (keys.NEXT, keys.REWARD_CLEAN) in data.keys(True)
