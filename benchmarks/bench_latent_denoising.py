"""What can theta do on a trained agent's latents? The offline study behind docs/diffusion.md.

    python benchmarks/bench_latent_denoising.py runs/<exp> --steps 3000 --variants default,iso

Loads a run's checkpoint (encoder, buffer, policy), rolls out held-out episodes whose clean
copies give the true latent ``zeta(clean window)``, and prints:

* the true latent noise ``RMS(s_tilde - zeta(clean))`` next to the training-time estimate
  (re-perturbation, ``LatentNoiseEstimator``), and how anisotropic it is;
* the MSE ratio of a *supervised* linear denoiser fitted on the held-out episodes
  themselves (clean targets, in-sample: an optimistic reference, not a bound for ADM);
* for each variant, a fresh theta trained by ``ADMLoss`` on the frozen encoder's buffer
  latents (guidance: previous perturbed latent and action) and its M1 ratio
  ``MSE(theta(s_tilde), zeta(clean)) / MSE(s_tilde, zeta(clean))`` along training.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    LatentNoiseEstimator,
    NoiseSchedule,
    ResidualMLPScoreNet,
    history_from_trajectory,
    keys,
)
from recipes.builders import build_env
from recipes.config import Config
from recipes.sac_cadiff import Trainer

#: variant -> ADM settings (whiten: ridge or None; delta_scale multiplies the auto delta's std)
VARIANTS: dict[str, dict] = {
    "default": dict(whiten=0.1, k0=1, sampling=2),  # the recipe's defaults
    "iso": dict(whiten=None, k0=1, sampling=2),  # no whitening: the first implementation
    "above_delta": dict(whiten=0.1, k0="delta", sampling=2),  # term A only on k > delta
    "iso_above_delta": dict(whiten=None, k0="delta", sampling=2),
    "low_half": dict(whiten=0.1, k0=1, sampling=2, low_step_fraction=0.5),
    "hidden128": dict(whiten=0.1, k0=1, sampling=2, hidden=128),
    # measured with term A above delta ("ad_"): docs/diffusion.md
    "ad_s1": dict(whiten=0.1, k0="delta", sampling=1),
    "ad_s4": dict(whiten=0.1, k0="delta", sampling=4),
    "ad_w1": dict(whiten=0.1, k0="delta", sampling=2, guidance_weight=1.0),
    "ad_delta_x0.6": dict(whiten=0.1, k0="delta", sampling=2, delta_scale=0.6),
    "ad_ridge0.01": dict(whiten=0.01, k0="delta", sampling=2),
    "ad_hidden128": dict(whiten=0.1, k0="delta", sampling=2, hidden=128),
}


def load(run: Path) -> Trainer:
    cfg = OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.load(run / "config.yaml"))
    cfg.resume = str(run / "checkpoint.pt")
    cfg.logger.log_dir = tempfile.mkdtemp(prefix="bench_latent_denoising_")
    cfg.logger.exp_name = run.name
    return Trainer(cfg)


@torch.no_grad()
def held_out(trainer: Trainer, episodes: int) -> dict[str, torch.Tensor]:
    """Latents of deterministic episodes on an unseen env seed: perturbed, clean, guidance."""
    agent, cfg = trainer.agent, trainer.cfg
    env = build_env(cfg, trainer.norm, seed=12345, state_dim=agent.state_dim, action_dim=1)
    parts: dict[str, list[torch.Tensor]] = {"tilde": [], "clean": [], "prev": [], "action": []}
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
    env.close()
    return {k: torch.cat(v) for k, v in parts.items()}


def report_noise(trainer: Trainer, data: dict[str, torch.Tensor]) -> None:
    noise = data["tilde"] - data["clean"]
    est = trainer.agent.noise_estimator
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
    x = torch.cat(
        [data["tilde"], data["prev"], data["action"], torch.ones_like(data["action"])], -1
    )
    fit = x @ torch.linalg.lstsq(x, data["clean"]).solution
    ratio = (fit - data["clean"]).pow(2).mean() / noise.pow(2).mean()
    print(f"supervised linear denoiser (in-sample) MSE ratio {ratio:.3f}")


def train_variant(trainer: Trainer, data, name: str, steps: int, seed: int) -> None:
    spec, agent = VARIANTS[name], trainer.agent
    torch.manual_seed(seed)
    d = agent.state_dim
    est = LatentNoiseEstimator(
        latent_dim=d, obs_noise_std=agent.noise_estimator.obs_noise_std.tolist()
    )
    batch = trainer.buffer.sample(4096)
    est.update(agent.encoder.module, batch[keys.HISTORY], obs_dim=agent.obs_dim)
    std = est.noise_std
    w = w_inv = None
    if spec["whiten"] is not None:
        w, w_inv, std = est.whitening(spec["whiten"])
    schedule = NoiseSchedule(num_steps=trainer.cfg.adm.num_steps)
    delta = schedule.delta_for_std(std * spec.get("delta_scale", 1.0))
    den = AsyncDiffusionDenoiser(
        network=ResidualMLPScoreNet(
            x_dim=d, guidance_dim=d + 1, hidden_dim=spec.get("hidden", trainer.cfg.adm.hidden)
        ),
        schedule=schedule,
        delta=delta,
        num_sampling_steps=spec["sampling"],
        guidance_weight=spec.get("guidance_weight", 0.0),
        project=nn.LayerNorm(d, elementwise_affine=False),
        whiten=w is not None,
    )
    if w is not None:
        den.set_whitening(w, w_inv)
    loss = ADMLoss(den, k0=spec["k0"], low_step_fraction=spec.get("low_step_fraction", 0.0))
    opt = torch.optim.Adam(den.network.parameters(), lr=trainer.cfg.optim.lr)
    base = (data["tilde"] - data["clean"]).pow(2).mean()
    guidance = torch.cat([data["prev"], data["action"]], -1)
    ratios = []
    for step in range(1, steps + 1):
        b = trainer.buffer.sample(256)
        with torch.no_grad():
            z, z_next = (
                agent.encoder.module(b[keys.HISTORY]),
                agent.encoder.module(b["next", keys.HISTORY]),
            )
        td = TensorDict(
            {keys.STATE_NOISY: z_next, keys.PREV_STATE: z, keys.PREV_ACTION: b[keys.ACTION]}, [256]
        )
        opt.zero_grad()
        loss(td)["loss_adm"].backward()
        opt.step()
        if step % max(1, steps // 4) == 0:
            with torch.no_grad():
                out = den.denoise(data["tilde"], guidance)
            ratios.append(f"{step}: {(out - data['clean']).pow(2).mean() / base:.3f}")
    print(f"{name:>11} (delta {delta}): M1 ratio after " + ", ".join(ratios), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder with checkpoint.pt and config.yaml")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--variants", default="default,iso,above_delta,iso_above_delta")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    trainer = load(args.run)
    if trainer.agent.noise_estimator is None:
        raise SystemExit("the run's agent has no latent theta with delta=auto")
    data = held_out(trainer, args.episodes)
    report_noise(trainer, data)
    for name in args.variants.split(","):
        if name not in VARIANTS:
            raise SystemExit(f"unknown variant {name!r}; choose from {sorted(VARIANTS)}")
        train_variant(trainer, data, name, args.steps, args.seed)


if __name__ == "__main__":
    main()
