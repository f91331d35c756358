"""What can theta do on a trained agent's latents? The offline study behind docs/diffusion.md.

    python benchmarks/experiments/bench_latent_denoising.py runs/<exp> --variants default,iso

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
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from benchmarks.experiments.latent_data import held_out, load, report_noise, report_oracles
from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    LatentNoiseEstimator,
    NoiseSchedule,
    ResidualMLPScoreNet,
    conditional_samples,
    keys,
)
from cadiff_torchrl.modules.latent_noise import latent_noise_response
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
    # one-call posterior mean from term B's score ("tw_"): docs/diffusion.md
    "tw_a": dict(whiten=0.1, k0=1, sampler="tweedie"),  # term A kept
    "tw_b": dict(whiten=0.1, k0=1, sampler="tweedie", term_a_weight=0.0),
    "tw_a_o10": dict(whiten=0.1, k0=1, sampler="tweedie", offset=10),
    "tw_a_o20": dict(whiten=0.1, k0=1, sampler="tweedie", offset=20),
    "tw_a_o40": dict(whiten=0.1, k0=1, sampler="tweedie", offset=40),
    "tw_b_o20": dict(whiten=0.1, k0=1, sampler="tweedie", term_a_weight=0.0, offset=20),
    # unconditional (w = -1: the null-token branch alone; the guidance shares the noise)
    "uncond": dict(whiten=0.1, k0=1, sampling=2, guidance_weight=-1.0),
    "ad_s1_uncond": dict(whiten=0.1, k0="delta", sampling=1, guidance_weight=-1.0),
    "tw_b_uncond": dict(
        whiten=0.1, k0=1, sampler="tweedie", term_a_weight=0.0, guidance_weight=-1.0
    ),
    "tw_a_uncond": dict(whiten=0.1, k0=1, sampler="tweedie", guidance_weight=-1.0),
}


def adm_options(spec: dict) -> tuple[dict, dict]:
    """(denoiser kwargs, ADMLoss kwargs) of a variant spec."""
    den = dict(
        sampler=spec.get("sampler", "ddim"),
        num_sampling_steps=spec.get("sampling", 2),
        score_offset=spec.get("offset", 1),
        guidance_weight=spec.get("guidance_weight", 0.0),
    )
    loss = dict(
        k0=spec["k0"],
        low_step_fraction=spec.get("low_step_fraction", 0.0),
        term_a_weight=spec.get("term_a_weight", 1.0),
    )
    return den, loss


def train_variant(trainer: Trainer, data, name: str, steps: int, seed: int) -> None:
    spec, agent = VARIANTS[name], trainer.agent
    den_kwargs, loss_kwargs = adm_options(spec)
    torch.manual_seed(seed)
    d = agent.state_dim
    est = LatentNoiseEstimator(
        latent_dim=d, obs_noise_std=agent.frontend.noise_estimator.obs_noise_std.tolist()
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
            x_dim=d,
            guidance_dim=d + agent.action_dim,
            hidden_dim=spec.get("hidden", trainer.cfg.adm.hidden),
        ),
        schedule=schedule,
        delta=delta,
        project=nn.LayerNorm(d, elementwise_affine=False),
        whiten=w is not None,
        **den_kwargs,
    )
    if w is not None:
        den.set_whitening(w, w_inv)

    @torch.no_grad()
    def batch(b: TensorDict) -> TensorDict:
        z, z_next = (
            agent.encoder.module(b[keys.HISTORY]),
            agent.encoder.module(b["next", keys.HISTORY]),
        )
        return TensorDict(
            {keys.LATENT: z_next, keys.PREV_STATE_DENOISED: z, keys.PREV_ACTION: b[keys.ACTION]},
            [256],
        )

    guidance = torch.cat([data["prev"], data["action"]], -1)
    ratios = fit_and_score(
        trainer,
        den,
        ADMLoss(den, **loss_kwargs),
        batch,
        steps,
        data["tilde"],
        guidance,
        data["clean"],
    )
    print(f"{name:>11} (delta {delta}): M1 ratio after " + ", ".join(ratios), flush=True)


def fit_and_score(trainer, den, loss, batch, steps, x, guidance, clean) -> list[str]:
    """Train ``den`` by ``loss`` on ``batch(buffer sample of 256)`` for ``steps`` Adam steps;
    the MSE ratio of ``den.denoise(x, guidance)`` to ``clean`` (against ``x``'s) at each
    quarter of the steps."""
    opt = torch.optim.Adam(den.network.parameters(), lr=trainer.cfg.optim.lr)
    base = (x - clean).pow(2).mean()
    ratios = []
    for step in range(1, steps + 1):
        td = batch(trainer.buffer.sample(256))
        opt.zero_grad()
        loss(td)["loss_adm"].backward()
        opt.step()
        if step % max(1, steps // 4) == 0:
            with torch.no_grad():
                out = den.denoise(x, guidance)
            ratios.append(f"{step}: {(out - clean).pow(2).mean() / base:.3f}")
    return ratios


def train_noisier2noise(trainer: Trainer, data, steps: int, seed: int, draws: int = 8) -> None:
    """Not ADM: a denoiser trained on re-perturbed pairs (Noisier2Noise, Moran et al. 2020).

    Input ``zeta(h + sigma eps)`` (the observed window perturbed once more with the known
    observation-noise std), target ``zeta(h)``, guidance (previous latent, action); no clean
    data. At test ``x_hat = mean over draws of 2 g(zeta(h + sigma eps)) - zeta(h + sigma eps)``
    (the correction for equal extra noise); also printed: ``g(zeta(h))`` applied directly."""
    agent = trainer.agent
    torch.manual_seed(seed)
    enc = agent.encoder.module
    sigma = agent.frontend.noise_estimator.obs_noise_std
    d, obs_dim = agent.state_dim, agent.obs_dim
    net = nn.Sequential(
        nn.Linear(2 * d + agent.action_dim, 256),
        nn.SiLU(),
        nn.Linear(256, 256),
        nn.SiLU(),
        nn.Linear(256, d),
    )
    opt = torch.optim.Adam(net.parameters(), lr=trainer.cfg.optim.lr)

    def g(z, guide):
        return z + net(torch.cat([z, guide], -1))

    def perturbed(window):
        noise = torch.randn(*window.shape[:-1], obs_dim)
        return latent_noise_response(enc, window, sigma, noise) + enc(window)

    base = (data["tilde"] - data["clean"]).pow(2).mean()
    guide_test = torch.cat([data["prev"], data["action"]], -1)
    out = []
    for step in range(1, steps + 1):
        b = trainer.buffer.sample(256)
        with torch.no_grad():
            y = enc(b[keys.NEXT, keys.HISTORY])
            z = perturbed(b[keys.NEXT, keys.HISTORY])
            guide = torch.cat([enc(b[keys.HISTORY]), b[keys.ACTION]], -1)
        opt.zero_grad()
        (g(z, guide) - y).pow(2).mean().backward()
        opt.step()
        if step % max(1, steps // 4) == 0:
            with torch.no_grad():
                direct = g(data["tilde"], guide_test)
                zs = [perturbed(data["window"]) for _ in range(draws)]
                corrected = torch.stack([2 * g(z, guide_test) - z for z in zs]).mean(0)
            r1 = (direct - data["clean"]).pow(2).mean() / base
            r2 = (corrected - data["clean"]).pow(2).mean() / base
            out.append(f"{step}: direct {r1:.3f} corrected {r2:.3f}")
    print("noisier2noise: M1 ratio after " + ", ".join(out), flush=True)


@torch.no_grad()
def report_generation(trainer: Trainer, rows: int = 1024) -> None:
    """Do the checkpoint's theta samples lie on the data, per DDIM generation step count?
    Spread ratio to the observed next latents and MSE of a sample to the observed next
    latent, on buffer transitions (guidance: the latent and the action)."""
    agent = trainer.agent
    b = trainer.buffer.sample(rows)
    z, z_next = agent.encoder.module(b[keys.HISTORY]), agent.encoder.module(b["next", keys.HISTORY])
    for steps in (1, 2, 3, 5):
        noise = torch.randn(rows, 2, agent.state_dim, generator=torch.Generator().manual_seed(0))
        s = conditional_samples(agent.theta, z, b[keys.ACTION], noise, num_steps=steps)[:, 0]
        spread = s.std(0).mean() / z_next.std(0).mean()
        print(
            f"generation, {steps} DDIM steps: spread ratio {spread:.3f}, "
            f"MSE to the observed next latent {(s - z_next).pow(2).mean():.3f}"
        )


#: reward variant -> ADM settings for a fresh phi (delta from the known reward noise)
REWARD_VARIANTS: dict[str, dict] = {
    "r_default": dict(k0=1, sampling=2),  # the recipe's defaults
    "r_s1": dict(k0=1, sampling=1),
    "r_above_delta": dict(k0="delta", sampling=1),
    "r_hidden128": dict(k0=1, sampling=1, hidden=128),
    "r_tw_a": dict(k0=1, sampler="tweedie"),
    "r_tw_b": dict(k0=1, sampler="tweedie", term_a_weight=0.0),
    "r_tw_a_o10": dict(k0=1, sampler="tweedie", offset=10),
    "r_tw_a_o20": dict(k0=1, sampler="tweedie", offset=20),
}


def train_reward_variant(trainer: Trainer, data, name: str, steps: int, seed: int) -> None:
    """A fresh phi trained by ``ADMLoss`` on the buffer's rewards, guided by the frozen
    encoder's latent and the action; M2 ratio on the held-out episodes."""
    spec, agent, cfg = REWARD_VARIANTS[name], trainer.agent, trainer.cfg
    den_kwargs, loss_kwargs = adm_options(spec)
    torch.manual_seed(seed)
    schedule = NoiseSchedule(num_steps=cfg.adm.num_steps)
    delta = schedule.delta_for_std(cfg.env.reward_noise / trainer.stats.reward_scale)
    den = AsyncDiffusionDenoiser(
        network=ResidualMLPScoreNet(
            x_dim=1,
            guidance_dim=agent.state_dim + agent.action_dim,
            hidden_dim=spec.get("hidden", cfg.adm.hidden),
        ),
        schedule=schedule,
        in_key=keys.REWARD,
        delta=delta,
        **den_kwargs,
    )

    @torch.no_grad()
    def batch(b: TensorDict) -> TensorDict:
        z = agent.encoder.module(b[keys.HISTORY])
        return TensorDict(
            {
                keys.REWARD: b[keys.NEXT, keys.REWARD],
                keys.PREV_STATE_DENOISED: z,
                keys.PREV_ACTION: b[keys.ACTION],
            },
            [256],
        )

    guidance = torch.cat([data["tilde"], data["next_action"]], -1)
    ratios = fit_and_score(
        trainer,
        den,
        ADMLoss(den, **loss_kwargs),
        batch,
        steps,
        data["reward"],
        guidance,
        data["reward_clean"],
    )
    print(f"{name:>11} (delta {delta}): M2 ratio after " + ", ".join(ratios), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder with checkpoint.pt and config.yaml")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--variants", default="default,iso,above_delta,iso_above_delta")
    parser.add_argument("--reward-variants", default="", help=f"from {sorted(REWARD_VARIANTS)}")
    parser.add_argument("--oracle-steps", type=int, default=0, help="0: skip the oracles")
    parser.add_argument("--noisier2noise", action="store_true")
    parser.add_argument("--generation", action="store_true", help="theta's sample quality")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    trainer = load(args.run)
    if trainer.agent.frontend.noise_estimator is None:
        raise SystemExit("the run's agent has no latent theta with delta=auto")
    data = held_out(trainer, args.episodes)
    report_noise(trainer, data)
    if args.generation:
        report_generation(trainer)
    if args.noisier2noise:
        train_noisier2noise(trainer, data, args.steps, args.seed)
    if args.oracle_steps:
        report_oracles(data, args.oracle_steps)
    for name in filter(None, args.reward_variants.split(",")):
        if name not in REWARD_VARIANTS:
            raise SystemExit(
                f"unknown reward variant {name!r}; choose from {sorted(REWARD_VARIANTS)}"
            )
        train_reward_variant(trainer, data, name, args.steps, args.seed)
    for name in filter(None, args.variants.split(",")):
        if name not in VARIANTS:
            raise SystemExit(f"unknown variant {name!r}; choose from {sorted(VARIANTS)}")
        train_variant(trainer, data, name, args.steps, args.seed)


if __name__ == "__main__":
    main()
