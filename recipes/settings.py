"""What a config resolves to: every ``"auto"`` and every rule that ties two fields, in one place.

:func:`resolve_run` is the one resolution of a run's config: validated (``recipes/checks.py``),
its variant's parts, the flat table of the settings actually used (:func:`resolve`: theta's
and phi's delta, whitening, what the RL loss reads, what trains zeta, the learning rates...),
the library's :class:`~cadiff_torchrl.spec.AgentSpec` the agent is built from
(:func:`agent_spec`) and the warnings a run starts with. The tests compare the table field
by field: ``preset=paper`` against the paper's Table II, and each override against the
defaults (an override changes only the settings it names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from cadiff_torchrl import AgentSpec, DenoiserSpec, gradient_table
from recipes.algos import algo_settings
from recipes.checks import validate
from recipes.variants import parts_of, theta_options

#: theta's delta on the latent with ``adm.delta=auto``: re-estimated from the latent noise.
ESTIMATED = "estimated from the latent noise"
#: theta's delta on raw observations, or phi's, with ``auto``: from the known noise std.
FROM_NOISE = "from the known noise std"


@dataclass(frozen=True)
class RunSettings:
    """A run's config resolved once (:func:`resolve_run`): what every later step reads.

    Attributes:
        parts: the variant's parts (``recipes/variants.py``: a spec of which parts exist,
            the library's defaults for their settings), checked against the config.
        settings: :func:`resolve`'s flat table of the settings used.
        spec: the library's description of the agent (:func:`agent_spec`).
        warnings: what the run says once at start (a denoiser with nothing to denoise,
            diagnostics withheld).
    """

    parts: AgentSpec
    settings: dict[str, Any]
    spec: AgentSpec
    warnings: tuple[str, ...]


def resolve_run(cfg) -> RunSettings:
    """Validate ``cfg`` (``env.pomdp=auto`` filled in place, ``recipes/checks.py``) and
    resolve it: the one place a run's config becomes what its parts are built from."""
    parts = validate(cfg)
    return _resolved(cfg, parts, algo_settings(cfg))


def _resolved(cfg, parts: AgentSpec, algo: dict[str, Any]) -> RunSettings:
    settings = _table(cfg, parts, algo)
    spec = _spec(cfg, parts, settings)
    messages = (*nothing_to_denoise(settings), *withheld(cfg).values())
    return RunSettings(parts=parts, settings=settings, spec=spec, warnings=messages)


def withheld(cfg) -> dict[str, str]:
    """The clean-copy diagnostics a run withholds, by input, with the reason: an env that
    brings its own noise (declared ``env.own_obs_noise`` / ``own_reward_noise``) passes it
    into the clean copies too, so a ratio against them divides by the library's noise only
    (or by nothing). SURE, which reads the declared std, still reports."""
    out = {}
    for name, field in (("obs", "own_obs_noise"), ("reward", "own_reward_noise")):
        if cfg.env[field] > 0:
            out[name] = (
                f"the clean copies of the {name} carry the env's own noise (env.{field}="
                f"{cfg.env[field]}): the clean-copy {name} diagnostics are withheld, SURE "
                "reports where its noise model holds"
            )
    return out


def known_noise(cfg) -> tuple[float, float]:
    """``(observation std, reward std)`` in raw units that the denoisers are told about: the
    noise the library adds (``env.obs_noise``, ``env.reward_noise``) and the noise the env
    brings itself (``env.own_obs_noise``, ``env.own_reward_noise``), independent, so their
    variances add."""
    env = cfg.env
    return math.hypot(env.obs_noise, env.own_obs_noise), math.hypot(
        env.reward_noise, env.own_reward_noise
    )


def resolve(cfg, parts: AgentSpec | None = None) -> dict[str, Any]:
    """The settings one run uses, as a flat ``{name: value}`` dict (JSON-friendly values).

    Denoiser entries (``theta.*``, ``phi.*``) appear only when the variant builds that
    denoiser; ``theta.delta`` / ``phi.delta`` is an int or :data:`ESTIMATED` /
    :data:`FROM_NOISE`. ``parts``: the variant's resolution, when the caller holds it (the
    agent); default :func:`~recipes.variants.components_of`.
    """
    parts = parts_of(cfg) if parts is None else parts
    return _table(cfg, parts, algo_settings(cfg))


def _table(cfg, parts: AgentSpec, algo: dict[str, Any]) -> dict[str, Any]:
    adm, bisim, optim = cfg.adm, cfg.bisim, cfg.optim
    obs_std, reward_std = known_noise(cfg)
    out: dict[str, Any] = {
        "variant": cfg.variant,
        "algo": cfg.algo,
        "env.name": cfg.env.name,
        "env.pomdp": cfg.env.pomdp,
        "env.obs_noise": float(cfg.env.obs_noise),
        "env.reward_noise": float(cfg.env.reward_noise),
        "collector.total_frames": int(cfg.collector.total_frames),
        "buffer.size": int(cfg.buffer.size),
        "buffer.batch_size": int(cfg.buffer.batch_size),
        "optim.lr": float(algo["lr"]),  # every optimiser group
        "optim.adam_beta1": float(algo["adam_beta1"]),
        "optim.gamma": float(optim.gamma),
        "optim.tau": float(optim.tau),
        "optim.target_entropy": (
            "-action_dim" if optim.target_entropy == "auto" else float(optim.target_entropy)
        ),
        "optim.max_grad_norm": None if optim.max_grad_norm is None else float(optim.max_grad_norm),
        "optim.policy_delay": int(algo["policy_delay"]),
        "encoder": parts.encoder,
        "encoder.separate_actor": bool(cfg.network.separate_encoders),
    }
    table = gradient_table(cfg.zeta_grad, theta_trains_zeta=parts.theta_trains_zeta)
    losses = ["loss_qvalue", *parts.bisim_terms, "loss_adm_state"]
    out["zeta.trained_by"] = (
        tuple(n for n in losses if "encoder" in table[n]) if parts.encoder else ()
    )
    theta = parts.theta
    if theta is not None:
        latent = parts.theta_space == "latent"
        delta: int | str = 0 if not theta.denoises else adm.delta
        if delta == "auto":
            delta = ESTIMATED if latent else FROM_NOISE
        estimate = latent and theta.denoises and (adm.delta == "auto" or adm.whiten)
        out.update(
            {
                "theta.input": "latent" if latent else "raw",
                "theta.denoises": theta.denoises,  # False: the no_obs_denoise ablation
                "theta.objective": _theta_objective(parts),
                "theta.network": adm.network,
                "theta.delta": delta,
                "theta.known_obs_noise": obs_std,
                "theta.noise_estimate": estimate,
                "theta.whiten": latent and theta.denoises and bool(adm.whiten),
                "theta.sampler": adm.sampler,
                "theta.sampling_steps": int(adm.sampling_steps),
                "theta.on_path": _theta_on_path(
                    theta_options(cfg)["state_on_path"], theta.denoises, latent
                ),
            }
        )
        if parts.encoder is not None and not latent:
            out["theta.before_encoder"] = True
        if theta.guidance == "window":
            out["theta.guidance"], out["theta.window"] = "window", int(adm.window)
        if theta.guidance == "latent":
            out["theta.guidance"] = "latent"
    if parts.phi is not None:
        out.update(
            {
                "phi.network": adm.network,
                "phi.delta": FROM_NOISE if adm.reward_delta == "auto" else int(adm.reward_delta),
                "phi.known_reward_noise": reward_std,
                "phi.sampler": adm.sampler,
                "phi.sampling_steps": int(adm.sampling_steps),
                "phi.on_path": "auto" if adm.reward_on_path == "auto" else bool(adm.reward_on_path),
            }
        )
    if theta is not None or parts.phi is not None:
        out.update(
            {
                "adm.num_steps": int(adm.num_steps),
                "adm.schedule": "linear",
                "adm.guidance_dropout": 0.5,  # ADMLoss's default: the paper's p = 1/2
                "adm.guidance_weight": float(adm.guidance_weight),
                "adm.k0": adm.k0,
                "adm.term_a_weight": float(adm.term_a_weight),
                "adm.low_step_fraction": float(adm.low_step_fraction),
            }
        )
    out["bisim.form"] = parts.bisim
    if parts.bisim == "paper":
        out["bisim.state_weight"] = float(bisim.state_weight)
        if "loss_bisim_reward" in parts.bisim_terms:
            out["bisim.reward_weight"] = float(bisim.reward_weight)
    if parts.bisim == "pairwise":
        out["bisim.c_r"], out["bisim.c_s"] = float(bisim.c_r), float(bisim.c_s)
    if parts.bisim in ("paper", "pairwise"):
        out["bisim.weight"] = bisim_weight(cfg, parts.bisim)
        out["bisim.num_samples"] = int(bisim.num_samples)
        out["bisim.generation_steps"] = int(bisim.generation_steps)
    return out


def _theta_on_path(option, denoises: bool, latent: bool) -> bool | str:
    """theta on the latent: ``adm.state_on_path``; on the observation: always, or ``"auto"``
    (the SURE gate)."""
    if option == "auto":
        return "auto"
    return denoises and (bool(option) or not latent)


def _theta_objective(parts: AgentSpec) -> str:
    """``"kalman"`` (the learned Kalman step), ``"adm"`` or ``"plain"`` (DMBP's diffusion)."""
    if parts.theta is not None and parts.theta.kind == "kalman":
        return "kalman"
    return "adm" if parts.theta is not None and parts.theta.asynchronous else "plain"


def bisim_weight(cfg, form: str | None) -> float:
    """``bisim.weight``, its ``"auto"`` resolved: 1, or ``network.latent_dim`` for the pairwise
    form (its RMS-unit squared error times d is in Euclidean units)."""
    weight = cfg.bisim.weight
    if weight == "auto":
        weight = cfg.network.latent_dim if form == "pairwise" else 1.0
    return float(weight)


def nothing_to_denoise(settings: dict[str, Any]) -> list[str]:
    """One message per denoiser that has nothing to denoise in a run of these settings
    (:func:`resolve`; its input carries no known noise, or its delta is fixed at 0): it is
    then the identity, and with theta so are both paper-form bisimulation terms."""
    messages = []
    auto = (ESTIMATED, FROM_NOISE)
    theta_delta = settings.get("theta.delta")
    if settings.get("theta.denoises") and (
        theta_delta == 0 or (theta_delta in auto and settings["theta.known_obs_noise"] == 0)
    ):
        bisim = (
            "; both paper-form bisimulation terms are identically 0"
            if settings["bisim.form"] == "paper"
            else ""
        )
        messages.append(
            "theta has nothing to denoise (env.obs_noise = env.own_obs_noise = 0 with "
            f"adm.delta=auto, or adm.delta=0): it is the identity{bisim}. For an env that "
            "brings its own sensor noise, declare its std with env.own_obs_noise"
        )
    phi_delta = settings.get("phi.delta")
    if phi_delta == 0 or (phi_delta in auto and settings["phi.known_reward_noise"] == 0):
        messages.append(
            "phi has nothing to denoise (env.reward_noise = env.own_reward_noise = 0 with "
            "adm.reward_delta=auto, or adm.reward_delta=0): it is the identity. For an env "
            "with its own reward noise, declare its std with env.own_reward_noise"
        )
    return messages


def agent_spec(cfg) -> AgentSpec:
    """The library's description of the front-end of ``cfg``: what
    :func:`~cadiff_torchrl.build.build_cadiff` builds (the variant's parts, each denoiser's
    delta rule and place on the path, the bisimulation, what trains zeta); not validated
    (:func:`resolve_run` validates)."""
    parts = parts_of(cfg)
    return _spec(cfg, parts, resolve(cfg, parts))


def _spec(cfg, parts: AgentSpec, settings: dict[str, Any]) -> AgentSpec:
    """``parts`` (the variant's spec: which parts exist) with every setting from the config,
    field by field; each denoiser's delta and place on the path as :func:`resolve` has them."""
    adm, bisim, net, buf = cfg.adm, cfg.bisim, cfg.network, cfg.buffer

    def denoiser(d: DenoiserSpec, name: str) -> DenoiserSpec:
        delta = settings[f"{name}.delta"]
        return replace(
            d,
            delta={ESTIMATED: "estimated", FROM_NOISE: "auto"}.get(delta, delta),
            on_path=settings[f"{name}.on_path"],
            network=adm.network,
            hidden=int(adm.hidden),
            num_steps=int(adm.num_steps),
            sampler=adm.sampler,
            sampling_steps=int(adm.sampling_steps),
            guidance_weight=float(adm.guidance_weight),
            k0=adm.k0,
            low_step_fraction=float(adm.low_step_fraction),
            term_a_weight=float(adm.term_a_weight),
            **({"whiten": settings["theta.whiten"]} if name == "theta" else {}),
        )

    return replace(
        parts,
        latent_dim=int(net.latent_dim),
        encoder_hidden=int(net.encoder_hidden),
        history=int(net.history),
        burn_in=int(buf.burn_in),
        block_targets=int(buf.block_targets),
        separate_actor_encoder=bool(net.separate_encoders),
        theta=None if parts.theta is None else denoiser(parts.theta, "theta"),
        phi=None if parts.phi is None else denoiser(parts.phi, "phi"),
        bisim_weight=bisim_weight(cfg, parts.bisim),  # DBC's too (resolve lists two forms')
        bisim_state_weight=float(bisim.state_weight),
        bisim_reward_weight=float(bisim.reward_weight),
        bisim_c_r=float(bisim.c_r),
        bisim_c_s=float(bisim.c_s),
        bisim_num_samples=int(bisim.num_samples),
        bisim_generation_steps=int(bisim.generation_steps),
        bisim_target_tau=float(bisim.target_tau),
        gamma=float(cfg.optim.gamma),
        zeta_grad=cfg.zeta_grad,
        noise_every=int(adm.noise_every),
        noise_momentum=float(adm.noise_momentum),
        whiten_reg=float(adm.whiten_reg),
    )
