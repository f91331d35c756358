"""The data of the latent-denoising study (``bench_latent_denoising.py``) and its references.

A run's checkpoint, held-out episodes whose clean copies give the true latent
``zeta(clean window)``, and what is measured before any theta is trained: the true latent
noise and its structure, and supervised oracles (denoisers trained *with* the clean values).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cadiff_torchrl import history_from_trajectory, keys
from recipes.builders import build_env
from recipes.config import load_run_config
from recipes.sac_cadiff import Trainer


def load(run: Path, untrained: bool = False) -> Trainer:
    """The run's agent from its newest checkpoint (``untrained``: freshly built from its
    config), logging into a temporary folder."""
    cfg = load_run_config(run / "config.yaml")  # in today's schema
    cfg.resume = None if untrained else str(run / "checkpoint.pt")
    cfg.logger.log_dir = tempfile.mkdtemp(prefix="bench_run_")
    cfg.logger.exp_name = run.name
    return Trainer(cfg)


@torch.no_grad()
def held_out(trainer: Trainer, episodes: int) -> dict[str, torch.Tensor]:
    """Latents of deterministic episodes on an unseen env seed: perturbed, clean, guidance."""
    agent, cfg = trainer.agent, trainer.cfg
    env = build_env(cfg, trainer.stats, agent.env_transforms(), seed=12345)
    names = ("tilde", "clean", "prev", "action", "next_action", "reward", "reward_clean", "window")
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in names}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(cfg.eval.max_steps, agent.policy(), break_when_any_done=True)
            is_init = torch.zeros(td.shape[0], dtype=torch.bool)
            is_init[0] = True
            clean = history_from_trajectory(
                td[keys.OBSERVATION_CLEAN], td[keys.ACTION], is_init, history=cfg.network.history
            )
            tilde = agent.encoder.module(td[keys.HISTORY])
            parts["tilde"].append(tilde)
            parts["clean"].append(agent.encoder.module(clean))
            parts["prev"].append(torch.cat([torch.zeros_like(tilde[:1]), tilde[:-1]]))
            parts["action"].append(td[keys.PREV_ACTION])
            parts["next_action"].append(td[keys.ACTION])
            parts["window"].append(td[keys.HISTORY])
            parts["reward"].append(td[keys.NEXT, keys.REWARD])
            parts["reward_clean"].append(td[keys.NEXT, keys.REWARD_CLEAN])
    env.close()
    out = {k: torch.cat(v) for k, v in parts.items()}
    out["reward_clean"] = out["reward_clean"] / trainer.stats.reward_scale  # normalised units
    return out


def supervised_oracle(inputs: torch.Tensor, target: torch.Tensor, base: torch.Tensor, steps: int):
    """Held-out MSE ratio of an MLP trained *with clean targets* on the first 3/4 of the
    rows and scored on the last 1/4: what a denoiser with these inputs can reach, at best
    (up to capacity and data), against ``base`` (the undenoised per-row squared error)."""
    n = inputs.shape[0]
    cut = (3 * n) // 4
    mu, sd = inputs[:cut].mean(0), inputs[:cut].std(0).clamp_min(1e-6)
    x = (inputs - mu) / sd
    net = nn.Sequential(
        nn.Linear(x.shape[-1], 256),
        nn.SiLU(),
        nn.Linear(256, 256),
        nn.SiLU(),
        nn.Linear(256, target.shape[-1]),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    best = float("inf")
    for step in range(1, steps + 1):
        idx = torch.randint(0, cut, (256,))
        opt.zero_grad()
        (net(x[idx]) - target[idx]).pow(2).mean().backward()
        opt.step()
        if step % 250 == 0:
            with torch.no_grad():
                err = (net(x[cut:]) - target[cut:]).pow(2).mean() / base[cut:].mean()
            best = min(best, float(err))
    return best


def report_noise(trainer: Trainer, data: dict[str, torch.Tensor]) -> None:
    noise = data["tilde"] - data["clean"]
    est = trainer.agent.frontend.noise_estimator
    print(f"true latent noise RMS/dim {noise.pow(2).mean().sqrt():.4f}", end="")
    if est is not None:
        print(f"; estimate {est.noise_std:.4f}; estimate's top-3 share {est.top_share(3):.3f}")
    centred = data["clean"] - data["clean"].mean(0)
    _, s, vh = torch.linalg.svd(centred, full_matrices=False)
    in_top3 = (noise @ vh[:3].T).pow(2).sum() / noise.pow(2).sum()
    noise_eig = torch.linalg.svd(noise - noise.mean(0), full_matrices=False)[1].pow(2)
    print(
        f"clean variance in its top-3 PCs {s[:3].pow(2).sum() / s.pow(2).sum():.3f}; noise "
        f"energy there {in_top3:.3f}; noise top-3 share {noise_eig[:3].sum() / noise_eig.sum():.3f}"
    )
    shift = (noise[1:] * noise[:-1]).sum(-1) / (noise[1:].norm(dim=-1) * noise[:-1].norm(dim=-1))
    print(f"cosine of the noise at t and t+1 {shift.mean():.3f}")
    # a bias, not zero-mean noise: the part of s_tilde - zeta(clean) that the clean latent
    # predicts (the encoder never saw clean windows); no denoiser of s_tilde alone removes it
    c1 = torch.cat([data["clean"], torch.ones_like(data["clean"][:, :1])], -1)
    cut = (3 * len(c1)) // 4  # fit on the first 3/4 of the rows, score on the rest
    fitted = c1[cut:] @ torch.linalg.lstsq(c1[:cut], noise[:cut]).solution
    explained = 1 - (noise[cut:] - fitted).pow(2).sum() / noise[cut:].pow(2).sum()
    mean_share = noise.mean(0).pow(2).sum() / noise.pow(2).sum(-1).mean()
    print(
        f"{len(c1)} held-out rows; noise mean's share of its energy {mean_share:.3f}; share "
        f"of the noise a linear function of zeta(clean) explains (held-out 1/4) {explained:.3f}"
    )
    x = torch.cat(
        [data["tilde"], data["prev"], data["action"], torch.ones_like(data["action"])], -1
    )
    fit = x @ torch.linalg.lstsq(x, data["clean"]).solution
    ratio = (fit - data["clean"]).pow(2).mean() / noise.pow(2).mean()
    print(f"supervised linear denoiser (in-sample) MSE ratio {ratio:.3f}")


def report_oracles(data: dict[str, torch.Tensor], steps: int) -> None:
    """Held-out supervised MLPs (clean targets): theta's and phi's inputs -> clean value."""
    base = (data["tilde"] - data["clean"]).pow(2).mean(-1)
    x = torch.cat([data["tilde"], data["prev"], data["action"]], -1)
    print(
        f"supervised MLP oracle, latent (held-out 1/4) MSE ratio "
        f"{supervised_oracle(x, data['clean'], base, steps):.3f}",
        flush=True,
    )
    base_r = (data["reward"] - data["reward_clean"]).pow(2).mean(-1)
    xr = torch.cat([data["reward"], data["tilde"], data["next_action"]], -1)
    print(
        f"supervised MLP oracle, reward (held-out 1/4) MSE ratio "
        f"{supervised_oracle(xr, data['reward_clean'], base_r, steps):.3f}; "
        f"without the noisy reward "
        f"{supervised_oracle(xr[:, 1:], data['reward_clean'], base_r, steps):.3f}",
        flush=True,
    )
