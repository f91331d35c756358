"""Shared by the recipe tests: the tiny config, Pendulum's env statistics, and an agent with
a batch of its own transitions."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from cadiff_torchrl import build_replay_buffer, keys
from recipes.agent import Agent
from recipes.builders import EnvStats, build_env
from recipes.sac_cadiff import make_config
from recipes.settings import agent_spec, resolve_run
from recipes.variants import VARIANTS as VARIANT_PARTS

VARIANTS = tuple(VARIANT_PARTS)

PENDULUM = EnvStats(
    obs_loc=(0.0, 0.0),
    obs_scale=(0.7, 0.7),
    reward_scale=3.0,
    action_low=(-2.0,),
    action_high=(2.0,),
)


#: A tiny run (400 frames on Pendulum-P by default: two segments, two evaluations) as
#: command-line overrides; :func:`tiny` builds its config, the subprocess tests pass them.
TINY = [
    "collector.total_frames=400",
    "collector.init_random_frames=200",
    "collector.frames_per_batch=100",
    "buffer.batch_size=32",
    "eval.every_frames=200",
    "eval.episodes=1",
    "eval.max_steps=30",
    "collector.reseed_every_frames=200",
    "checkpoint.every_frames=200",
    "env.norm_frames=100",
    "logger.progress_bar=false",
    "network.hidden=32",
    "adm.hidden=32",
]


def tiny(tmp_path: Path, variant: str, *extra: str, preset: str = "pendulum"):
    """A tiny run of ``variant``; ``cadiff_latent``: cadiff with theta on zeta's latent (the
    recipe's ``method=cadiff_latent``)."""
    named = ["variant=cadiff", "adm.state_space=latent"] if variant == "cadiff_latent" else []
    overrides = [*(named or [f"variant={variant}"]), *TINY, f"logger.log_dir={tmp_path}", *extra]
    return make_config(preset, overrides)


def agent_and_batch(variant: str, tmp_path: Path, *extra: str):
    cfg = tiny(tmp_path, variant, *extra)
    agent = build_agent(cfg)
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        data = env.rollout(40, agent.policy(), break_when_any_done=False)
    batch = replay_batch(cfg, data)
    agent.before_update(batch, 0)  # theta's delta from the latent-noise estimate
    _fit_denoisers(agent, batch)
    return agent, batch


def build_agent(cfg, stats: EnvStats = PENDULUM) -> Agent:
    """The recipe's agent of ``cfg`` (validated and resolved as a run resolves it)."""
    return Agent(cfg, stats, resolve_run(cfg))


def replay_batch(cfg, data):
    """One batch of the recipe's replay buffer holding the rollout ``data``: transitions, or
    the recurrent encoder's ``[blocks, block_len]`` blocks (``BlockSampler``)."""
    buffer = build_replay_buffer(agent_spec(cfg), cfg.buffer.size, cfg.buffer.batch_size)
    buffer.store(data)
    return buffer.sample_batch()


def _fit_denoisers(agent, batch, steps: int = 30) -> None:
    """Train theta and phi on their ADM losses for a few steps, on this batch's inputs. An
    untrained score network predicts eps = 0 (zero output layer), which hides every gradient
    path through it, and generates samples far outside the batch's reward range, where the
    bisimulation's reward clip cuts the gradient; a briefly trained one does neither."""
    front = agent.frontend
    # theta before zeta (the default cadiff's Kalman step) has no score network: phi only
    theta_loss = None if front.theta_first else front.adm_state_loss
    losses = [m for m in (theta_loss, front.adm_reward_loss) if m is not None]
    if not losses:
        return
    with torch.no_grad():
        # one forward first: the order of random draws the tests' seed-0 batches were made
        # under (without it, term-B-only phi samples of one test all fall outside the clip)
        front(batch)
        source = front.denoised_observations(batch) if front.theta_first else batch
        batch, td_t, s_tilde_next = front.causal_states(source)  # the trained transitions
    # the front-end's guidance: theta's s_hat_t on the latent (on the RL path or not), else
    # the RL state
    state = keys.STATE_DENOISED if theta_loss is not None else front.out_key
    guide = {keys.PREV_STATE_DENOISED: td_t.get(state), keys.PREV_ACTION: batch["action"]}
    nxt = batch.get("next")
    x_state = nxt.get(keys.OBSERVATION)  # DMBP: theta on the raw observation
    if s_tilde_next is not None:
        x_state = s_tilde_next
    inputs = {
        front.adm_state_loss: {"x": x_state},
        front.adm_reward_loss: {"x": nxt.get(keys.REWARD)},
    }
    params = [p for m in losses for p in m.denoiser.network.parameters()]
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(steps):
        total = sum(
            m(TensorDict({m.tensor_keys.x: inputs[m]["x"], **guide}, batch.batch_size))["loss_adm"]
            for m in losses
        )
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
    agent.zero_grad(set_to_none=True)
