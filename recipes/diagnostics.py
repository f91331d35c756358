"""Does each CaDiff part do work? Measurements on evaluation episodes (clean copies allowed).

Evaluation envs keep the clean copies (docs/method.md §1), so on the trained agent's own held-out
episodes we can measure what training cannot see:

* latent denoising (issue M1): ``MSE(s_hat, zeta(clean window)) / MSE(s_tilde, zeta(clean
  window))`` (< 1: theta moves the latent toward the clean one), and the true latent noise
  ``RMS(s_tilde - zeta(clean window))`` next to the training-time estimate;
* theta's noise-prediction error at the step its sampler reads (``theta.read_step``: delta + 1
  for Tweedie, delta for DDIM/DDPM) on clean latents diffused to that step
  (``eps_mse_at_read_step``; 1 = predicts nothing);
* reward denoising (M2): ``MSE(r_hat, r_clean) / MSE(r, r_clean)`` in normalised units;
* both ratios again with the 2-step DDIM chain from delta in place of the configured sampler
  (``*_mse_ratio_ddim``, on the same episodes and guidance; absent when DDIM is configured);
* the same ratios *estimated without the clean copies* (``*_sure_ratio``: Stein's unbiased
  risk estimate, ``cadiff_torchrl.metrics.sure``) wherever the noise model holds: phi on the
  reward and theta on the raw observation, whose input noise is Gaussian with a known std.
  On the latent it does not (zeta's output carries noise that is neither Gaussian, isotropic
  nor fixed): no SURE there. :func:`sure_sums` gives the same sums on a training batch the
  denoisers have not trained on yet, which is how a denoiser can certify itself in training.

The ratios measure what theta and phi do, whether or not the RL loss reads their outputs
(``adm.state_on_path``, ``adm.reward_on_path``): off the path they say what putting them on
it would do to the actor's and the critic's inputs.

Only this module and evaluation read clean keys; no loss does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from cadiff_torchrl import keys
from cadiff_torchrl.metrics.information import features_information_ratio, information_ratio
from cadiff_torchrl.metrics.sure import sure_terms
from recipes.settings import withheld

#: One draw for every call of a SURE: a denoiser whose sampler draws noise is then a function.
SURE_SEED = 0


@dataclass
class SureGate:
    """``adm.reward_on_path=auto``: phi sits on the critic's path while its running SURE
    ratio (an exponential mean of each new batch's, before the batch is trained on) is below
    1, that is while SURE says phi moves the reward toward the clean one; off otherwise.

    ``adm.state_on_path=auto`` (theta on the observation before zeta): the same rule on the
    ``obs`` ratio of each evaluation's steps (``momentum=1``: the latest evaluation decides
    until the next), the front-end's ``state_on_path`` switch; off until the first."""

    momentum: float = 0.1
    ratio: float | None = None
    name: str = "reward"  # the SURE ratio read: f"{name}_sure_ratio"
    switch: str = "reward_on_path"  # the front-end's attribute it sets

    def update(self, ratio: float) -> bool:
        """Fold in one batch's ratio; whether phi is on the path for the next updates."""
        m = self.momentum
        self.ratio = ratio if self.ratio is None else (1 - m) * self.ratio + m * ratio
        return self.ratio < 1.0

    def step(self, frontend, ratios: dict[str, float]) -> dict[str, float]:
        """Gate ``frontend``'s input by one batch's :func:`sure_ratios`; what to log."""
        key = f"{self.name}_sure_ratio"
        if key not in ratios:
            return {}
        on = self.update(ratios[key])
        setattr(frontend, self.switch, on)
        return {self.switch: float(on), f"{self.name}_sure_running": float(self.ratio)}

    def state(self) -> float:
        """The running ratio for a checkpoint (-1: none yet)."""
        return -1.0 if self.ratio is None else float(self.ratio)

    def restore(self, frontend, ratio: float) -> None:
        """A checkpoint's running ratio, and the input's place on the path with it."""
        self.ratio = None if ratio < 0 else ratio
        setattr(frontend, self.switch, self.ratio is not None and self.ratio < 1.0)


def _theta_on_obs(agent) -> bool:
    """theta denoises the observation (DMBP's, or before zeta)."""
    return agent.theta is not None and agent.theta.in_keys[0] == keys.OBSERVATION


def _acting_state(agent, td: TensorDictBase) -> torch.Tensor:
    """The state acting read after theta (theta's s_hat, else the policy's input)."""
    after = agent.theta is not None and not agent.frontend.theta_first
    return td.get(keys.STATE_DENOISED if after else agent.policy_key)


def _reward_guidance(agent, td: TensorDictBase) -> torch.Tensor:
    """phi's guidance for the steps of ``td``: the acting state and the action."""
    s_hat = _acting_state(agent, td)
    return torch.cat([s_hat, td.get(keys.ACTION).to(s_hat.dtype)], dim=-1)


@torch.no_grad()
def sure_sums(agent, td: TensorDictBase) -> dict[str, float]:
    """SURE of phi (``reward_sure``) and of a raw-observation theta (``obs_sure``) on the
    transitions ``td`` (acting-time entries present), with their noise sums
    (``*_sure_noise``: the input's own expected squared error) and what their standard
    error needs (``*_sure_sq``, ``*_sure_steps``: each step's risk squared, summed, and the
    number of steps); nothing for a denoiser without a known noise std."""
    out: dict[str, float] = {}

    def fixed(denoiser, guidance):
        return lambda x: denoiser.denoise(
            x, guidance, generator=torch.Generator(device=x.device).manual_seed(SURE_SEED)
        )

    def add(name: str, risk: torch.Tensor, var: torch.Tensor) -> None:
        per_step = risk.reshape(-1, risk.shape[-1]).sum(-1)
        out[f"{name}_sure"], out[f"{name}_sure_noise"] = float(risk.sum()), float(var.sum())
        out[f"{name}_sure_sq"] = float(per_step.pow(2).sum())
        out[f"{name}_sure_steps"] = float(per_step.numel())

    probe = torch.Generator().manual_seed(SURE_SEED + 1)
    if agent.phi is not None and agent.reward_noise_std > 0:
        guidance = _reward_guidance(agent, td)
        reward = td.get((keys.NEXT, keys.REWARD))
        denoise = fixed(agent.phi, guidance)
        add("reward", *sure_terms(denoise, reward, agent.reward_noise_std, generator=probe))
    if _theta_on_obs(agent) and min(agent.obs_noise_std) > 0:
        obs = td.get(keys.OBSERVATION)
        guidance = _stored_guidance(agent.theta, td, obs)
        std = torch.tensor(agent.obs_noise_std)
        add("obs", *sure_terms(fixed(agent.theta, guidance), obs, std, generator=probe))
    return out


def sure_ratios(sums: dict[str, float]) -> dict[str, float]:
    """``reward_sure_ratio`` / ``obs_sure_ratio`` of :func:`sure_sums`' (pooled) sums, and
    their standard errors (``*_sure_se``: the spread of the steps' risks over the root of
    their number, in the ratio's units; steps taken as independent)."""
    out = {}
    for name in ("reward", "obs"):
        if f"{name}_sure" not in sums:
            continue
        n, noise = sums[f"{name}_sure_steps"], sums[f"{name}_sure_noise"]
        mean = sums[f"{name}_sure"] / n
        spread = max(sums[f"{name}_sure_sq"] / n - mean**2, 0.0) ** 0.5
        out[f"{name}_sure_ratio"] = sums[f"{name}_sure"] / noise
        out[f"{name}_sure_se"] = spread / n**0.5 / (noise / n)
    return out


@torch.no_grad()
def denoising_quality(agent, episodes: list[TensorDictBase], *, reward_scale: float):
    """Pooled squared errors over ``episodes`` (each one rollout from a reset, ``[T]``).

    Returns:
        dict of floats: ``latent_mse_ratio``, ``latent_noise_true`` (with an encoder and
        theta), ``encoder_burn_in_gap`` (recurrent encoder: RMS of an update's latent minus
        acting's over the RMS latent), ``obs_mse_ratio`` (theta on raw observations),
        ``reward_mse_ratio`` (with phi), ``reward_sure_ratio`` / ``obs_sure_ratio`` (the
        clean-free estimates of those two ratios, :func:`sure_sums`),
        ``latent_information_ratio`` / ``obs_information_ratio`` (theta's, against the clean
        copies: what no rescaling can fake, ``cadiff_torchrl.metrics.information``),
        ``latent_obs_information_ratio`` (with an encoder: how much of the clean observation
        zeta's latent, what the actor and the critic read, carries against the noisy
        observation, by the same affine fits); absent entries do not apply.
    """
    sums: dict[str, float] = {}
    held = withheld(agent.cfg)

    def add(name: str, value: torch.Tensor) -> None:
        sums[name] = sums.get(name, 0.0) + float(value)

    rows: dict[str, list[torch.Tensor]] = {}  # (denoised, noisy, clean) per input, all steps

    def keep(name: str, denoised, noisy, clean) -> None:
        for part, value in zip(("hat", "tilde", "clean"), (denoised, noisy, clean), strict=True):
            rows.setdefault(f"{name}_{part}", []).append(value.reshape(-1, value.shape[-1]))

    for td in episodes:
        for name, value in sure_sums(agent, td).items():
            sums[name] = sums.get(name, 0.0) + value
        s_hat = _acting_state(agent, td)
        latent_theta = agent.theta is not None and not _theta_on_obs(agent)
        if "obs" in held:
            pass
        elif agent.encoder is not None:
            clean = td.get(keys.OBSERVATION_CLEAN)
            z_clean = agent.encoder.episode_latents(clean, td.get(keys.ACTION))
            gap = _burn_in_gap(agent.encoder, td)
            if gap is not None:
                add("gap", gap[0])
                add("gap_ref", gap[1])
            s_tilde = td.get(keys.LATENT)
            add("tilde", (s_tilde - z_clean).pow(2).sum())
            keep("zeta", s_tilde, td.get(keys.OBSERVATION), clean)  # what the losses read
            if latent_theta:
                add("hat", (s_hat - z_clean).pow(2).sum())
                keep("latent", s_hat, s_tilde, z_clean)
            if latent_theta and agent.theta.sampler != "ddim":
                guidance = _stored_guidance(agent.theta, td, s_tilde)
                s_ddim = agent.theta.denoise(s_tilde, guidance, sampler="ddim")
                add("hat_ddim", (s_ddim - z_clean).pow(2).sum())
            add("latent_count", torch.tensor(s_tilde.numel()))
            if latent_theta and agent.theta.delta > 0:
                add("eps_err", _eps_error_at_read_step(agent.theta, z_clean, td))
        if "obs" not in held and _theta_on_obs(agent):  # DMBP's theta, or theta before zeta
            obs, clean = td.get(keys.OBSERVATION), td.get(keys.OBSERVATION_CLEAN)
            s_hat = td.get(keys.STATE_DENOISED)
            if not agent.frontend.state_on_path:  # gated off: theta's own output, as SURE's
                s_hat = agent.theta.denoise(obs, _stored_guidance(agent.theta, td, obs))
            add("obs", (obs - clean).pow(2).sum())
            add("obs_hat", (s_hat - clean).pow(2).sum())
            keep("obs", s_hat, obs, clean)
        if agent.phi is not None and "reward" not in held:
            reward = td.get((keys.NEXT, keys.REWARD))
            clean = td.get((keys.NEXT, keys.REWARD_CLEAN)) / reward_scale
            guidance = _reward_guidance(agent, td)
            r_hat = agent.phi.denoise(reward, guidance)
            add("r", (reward - clean).pow(2).sum())
            add("r_hat", (r_hat - clean).pow(2).sum())
            if agent.phi.sampler != "ddim":
                r_ddim = agent.phi.denoise(reward, guidance, sampler="ddim")
                add("r_hat_ddim", (r_ddim - clean).pow(2).sum())
    out: dict[str, float] = {}
    if "tilde" in sums:
        out["latent_noise_true"] = (sums["tilde"] / sums["latent_count"]) ** 0.5
        if "hat" in sums:
            out["latent_mse_ratio"] = sums["hat"] / max(sums["tilde"], 1e-12)
        if "hat_ddim" in sums:
            out["latent_mse_ratio_ddim"] = sums["hat_ddim"] / max(sums["tilde"], 1e-12)
        if "eps_err" in sums:
            out["eps_mse_at_read_step"] = sums["eps_err"] / sums["latent_count"]
    if "gap" in sums:
        out["encoder_burn_in_gap"] = (sums["gap"] / max(sums["gap_ref"], 1e-12)) ** 0.5
    if "obs" in sums:
        out["obs_mse_ratio"] = sums["obs_hat"] / max(sums["obs"], 1e-12)
    if "r" in sums:
        out["reward_mse_ratio"] = sums["r_hat"] / max(sums["r"], 1e-12)
    if "r_hat_ddim" in sums:
        out["reward_mse_ratio_ddim"] = sums["r_hat_ddim"] / max(sums["r"], 1e-12)
    for name in ("latent", "obs"):
        if f"{name}_hat" in rows:
            hat, tilde, clean = (torch.cat(rows[f"{name}_{p}"]) for p in ("hat", "tilde", "clean"))
            if hat.shape[0] > 2 * (hat.shape[1] + 1):  # enough steps for an affine fit
                out[f"{name}_information_ratio"] = information_ratio(hat, tilde, clean)
    if "zeta_hat" in rows and float(agent.cfg.env.obs_noise) > 0:
        latent, obs, clean = (torch.cat(rows[f"zeta_{p}"]) for p in ("hat", "tilde", "clean"))
        if latent.shape[0] > 2 * (max(latent.shape[1], obs.shape[1]) + 1):
            out["latent_obs_information_ratio"] = features_information_ratio(latent, obs, clean)
    return {**out, **sure_ratios(sums)}


def _stored_guidance(theta, td: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
    """theta's guidance as acting used it: the carried ``(s_hat_{t-1}, a_{t-1})``, or the
    window of the steps before t."""
    return torch.cat([td.get(k).to(like.dtype) for k in theta.in_keys[1:]], dim=-1)


def _burn_in_gap(encoder, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor] | None:
    """How far an update's latents (a recurrent encoder started ``burn_in`` steps back from a
    zero state) are from acting's (carried from the episode start), on the rows the update
    computes: summed squared difference and summed squared acting latent (None where the
    update reads acting's latents by construction, or the episode is too short)."""
    replayed = encoder.replay_latents(td.get(encoder.in_keys[0]), td.get(keys.ACTION))
    if replayed is None:
        return None
    acting = td.get(keys.LATENT)[-replayed.shape[0] :]
    return (replayed - acting).pow(2).sum(), acting.pow(2).sum()


def _eps_error_at_read_step(theta, z_clean: torch.Tensor, td: TensorDictBase) -> torch.Tensor:
    """Summed squared noise-prediction error of theta at ``k = theta.read_step`` on *clean*
    latents diffused to that step (per dim, 1 = predicts nothing): the prediction its sampler
    relies on (Tweedie reads ``delta + 1``, the chains start at ``delta``)."""
    step = theta.read_step
    x0 = theta.to_diffusion(z_clean, 0)
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0)).to(x0)
    x_k = theta.schedule.add_noise(x0, eps, step)
    guidance = torch.cat(
        [td.get(keys.PREV_STATE_DENOISED), td.get(keys.PREV_ACTION).to(x0.dtype)], -1
    )
    pred = theta.network(x_k, torch.full((), step, device=x0.device), guidance)
    return (pred - eps).pow(2).sum()


def zeta_gradients(agent, losses: TensorDictBase, weights: dict[str, float]) -> dict[str, float]:
    """Norm of the gradient each (weighted) loss sends into zeta, and each one's cosine
    with the critic's (``grad_zeta/<loss>``, ``grad_zeta_cos/<loss>``). Keeps the graph."""
    if agent.encoder is None:
        return {}
    params = [p for p in agent.encoder.parameters() if p.requires_grad]
    grads: dict[str, torch.Tensor] = {}
    for name, weight in weights.items():
        if "encoder" not in agent.table.get(name, frozenset()):
            continue
        g = torch.autograd.grad(
            losses.get(name) * weight, params, retain_graph=True, allow_unused=True
        )
        grads[name] = torch.cat(
            [
                (gi if gi is not None else torch.zeros_like(p)).reshape(-1)
                for gi, p in zip(g, params, strict=True)
            ]
        )
    out = {f"grad_zeta/{k}": float(v.norm()) for k, v in grads.items()}
    critic = grads.get("loss_qvalue")
    for name, flat in grads.items():
        if critic is not None and name != "loss_qvalue":
            denom = float(critic.norm() * flat.norm())
            out[f"grad_zeta_cos/{name}"] = float(critic @ flat) / denom if denom > 0 else 0.0
    return out
