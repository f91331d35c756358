"""What each ``variant=`` is made of (docs/method.md §4): the library's
:class:`~cadiff_torchrl.spec.AgentSpec` of its parts.

The one place a variant is given meaning: :data:`VARIANTS` are specs (which parts exist,
with the library's defaults); :func:`variant_parts` applies the config's choices of form
(the bisimulation's, the encoder's kind, theta's space, guidance and kind) and
:func:`checked_parts` checks them against the fields they read. ``recipes/settings.py``
then fills the spec's settings from the config, field by field. Which parameters each loss
trains is the library's gradient table, re-exported here for the recipe's readers.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from cadiff_torchrl import AgentSpec, DenoiserSpec, check_bisimulation_weights
from cadiff_torchrl.spec import GRADIENT_TABLE, gradient_table
from recipes.errors import ConfigError, require

_NOTHING: dict[str, Any] = dict(encoder=None, theta_space=None, theta=None, phi=None, bisim=None)

#: Each variant's parts (the library's defaults for everything else; ``cadiff``: recurrent
#: zeta, theta on its latent, phi, the paper-form bisimulation).
VARIANTS: dict[str, AgentSpec] = {
    "cadiff": AgentSpec(),
    "sac": AgentSpec(**_NOTHING),
    # theta on the observation, on the path, plain diffusion from delta; no encoder
    "dmbp": AgentSpec(
        **{
            **_NOTHING,
            "theta_space": "observation",
            "theta": DenoiserSpec(asynchronous=False, on_path=True),
        }
    ),
    "dbc": AgentSpec(**{**_NOTHING, "encoder": "recurrent", "bisim": "dbc"}),
    # recurrent SAC: the same encoder, trained by the critic only (isolates the encoder)
    "sac_encoder": AgentSpec(**{**_NOTHING, "encoder": "recurrent"}),
    "no_bisim": AgentSpec(bisim=None),
    # theta kept only as the bisimulation's generative model (delta 0 on the path)
    "no_obs_denoise": AgentSpec(theta=DenoiserSpec(delta="estimated", whiten=True, denoises=False)),
    "no_reward_denoise": AgentSpec(phi=None),
}


#: theta's options (``adm.<name>``) as every variant had them before they were the variant's:
#: every variant's but cadiff's today, cadiff's with theta on the latent, and what a config
#: saved without them ran with (``recipes/config.py::load_run_config``).
THETA_OPTIONS_BEFORE: dict[str, Any] = {
    "state_space": "latent",
    "guidance": "carried",
    "state_denoiser": "diffusion",
    "state_on_path": False,
}

#: The default cadiff's theta (docs/method.md §6): the learned Kalman step on the observation
#: before the recurrent zeta, guided by the window before t, on the path while the last
#: evaluation's SURE says it helps (the denoisers' tier ran it as method=theta_obs_kalman_gated).
CADIFF_THETA: dict[str, Any] = {
    "state_space": "observation",
    "guidance": "window",
    "state_denoiser": "kalman",
    "state_on_path": "auto",
}


def theta_options(cfg) -> dict[str, Any]:
    """``cfg``'s theta options (:data:`THETA_OPTIONS_BEFORE`'s keys), a null one the
    variant's: ``cadiff`` puts theta on the observation, with :data:`CADIFF_THETA`'s options
    there; every other variant, and cadiff on the latent, has :data:`THETA_OPTIONS_BEFORE`."""
    given = {k: cfg.adm.get(k) for k in THETA_OPTIONS_BEFORE if cfg.adm.get(k) is not None}
    space = given.get("state_space", "observation" if cfg.variant == "cadiff" else "latent")
    cadiff_obs = cfg.variant == "cadiff" and space == "observation"
    return {**(CADIFF_THETA if cadiff_obs else THETA_OPTIONS_BEFORE), **given, "state_space": space}


def parts_of(cfg) -> AgentSpec:
    """The parts the run of ``cfg`` builds (:func:`variant_parts` of its fields)."""
    adm, options = cfg.adm, theta_options(cfg)
    return variant_parts(
        cfg.variant,
        cfg.bisim.form,
        cfg.network.encoder,
        state_space=options["state_space"],
        guidance=options["guidance"],
        window=int(adm.get("window", 4)),
        kind="kalman" if options["state_denoiser"] == "kalman" else "diffusion",
        trains_zeta=bool(adm.get("state_trains_zeta", False)),
    )


def variant_parts(
    variant: str,
    form: str,
    encoder: str = "recurrent",
    *,
    state_space: str = "latent",
    guidance: str = "carried",
    window: int = 4,
    kind: str = "diffusion",
    trains_zeta: bool = False,
) -> AgentSpec:
    """The spec of ``variant`` with ``bisim.form`` (``"paper"`` or ``"pairwise"``), the
    encoder kind (``"recurrent"`` or ``"window"``) and theta's space beside an encoder
    (``adm.state_space``: ``"latent"``, or ``"observation"``, before zeta), guidance and kind,
    and whether theta's loss trains zeta (``adm.state_trains_zeta``).

    ``cadiff`` with theta on the observation has no bisimulation in the paper form (it
    samples theta's latents; the pairwise form is refused there, naming ``adm.state_space``).
    In the paper form the target is guided by ``s_hat_t`` and the prediction by
    ``zeta(o_t)``: with theta the identity (``no_obs_denoise``) the two are equal and both
    terms vanish identically, so that variant then needs neither theta nor a bisimulation
    loss. The pairwise form uses theta's predictions whatever theta does on the path.

    Raises:
        ConfigError: on a combination the library's spec refuses, naming the field.
    """
    spec = VARIANTS[variant]
    theta, space, bisim = spec.theta, spec.theta_space, spec.bisim
    if space == "latent" and state_space == "observation":
        space = "observation"
    if bisim == "paper":  # CaDiff's bisimulation: the configured form
        denoises = theta is not None and theta.denoises
        bisim = form if (form == "pairwise" or denoises) else None
        if variant == "cadiff" and space == "observation" and form == "paper":
            bisim = None  # the paper form samples latents: none beside theta on the observation
    if theta is not None and not theta.denoises and bisim != "pairwise":
        theta, space = None, None
    if theta is not None:
        theta = replace(theta, guidance=guidance, window=window, kind=kind)
    fields: dict[str, Any] = dict(theta_space=space, theta=theta, bisim=bisim)
    if trains_zeta:
        fields["theta_trains_zeta"] = True
    if spec.encoder is not None:
        fields["encoder"] = encoder
    try:
        return replace(spec, **fields)
    except ValueError as err:
        field = {"theta_space": "adm.state_space", "theta.guidance": "adm.guidance",
                 "theta.kind": "adm.state_denoiser", "bisim": "adm.state_space",
                 "theta.window": "adm.window",
                 "theta_trains_zeta": "adm.state_trains_zeta"}  # fmt: skip
        name = next((v for k, v in field.items() if str(err).startswith(k)), "variant")
        latent = "; adm.state_space=latent (method=cadiff_latent) puts theta on zeta's latent"
        hint = latent if variant == "cadiff" and name == "adm.state_space" else ""
        raise ConfigError(f"{name}: {err} (variant={variant!r}{hint})") from None


def checked_parts(cfg) -> AgentSpec:
    """:func:`parts_of`, checked against the config fields the parts read (the recurrent
    encoder's blocks, a separate actor encoder, what trains zeta, the pairwise weights);
    :class:`~recipes.errors.ConfigError` names the field."""
    parts = parts_of(cfg)
    col, buf = cfg.collector, cfg.buffer
    first = max(col.init_random_frames, col.frames_per_batch)  # frames at the first update
    if parts.encoder == "recurrent":
        require(
            buf.batch_size % buf.block_targets == 0,
            "buffer.batch_size",
            f"must be a multiple of buffer.block_targets={buf.block_targets} (the recurrent "
            f"encoder trains on blocks), got {buf.batch_size}",
        )
        per_stream = first // col.num_workers
        require(
            per_stream >= buf.burn_in + buf.block_targets,
            "buffer.burn_in",
            f"burn_in + block_targets = {buf.burn_in + buf.block_targets} steps exceed the "
            f"{per_stream} steps per stream available at the first update",
        )
    require(
        not cfg.network.separate_encoders
        or (parts.encoder == "recurrent" and parts.theta is None and parts.bisim is None),
        "network.separate_encoders",
        f"gives the actor its own encoder beside the critic's, for a recurrent baseline "
        f"(the recurrent encoder, no theta, no bisimulation: sac_encoder); "
        f"variant={cfg.variant!r}, network.encoder={cfg.network.encoder!r}",
    )
    require(
        cfg.zeta_grad != "bisim" or (parts.encoder and parts.bisim is not None),
        "zeta_grad",
        f"'bisim' trains zeta by the bisimulation loss alone, which variant={cfg.variant!r} "
        "does not have (the encoder would never learn)",
    )
    on_obs, options = parts.theta_space == "observation", theta_options(cfg)
    require(
        options["guidance"] == "carried" or on_obs,
        "adm.guidance",
        f"{options['guidance']!r} guides theta on the observation (variant=dmbp or "
        f"adm.state_space=observation), got theta on {parts.theta_space!r}",
    )
    require(
        options["state_denoiser"] == "diffusion" or on_obs,
        "adm.state_denoiser",
        f"'kalman' denoises the observation (variant=dmbp or adm.state_space=observation), "
        f"got theta on {parts.theta_space!r}",
    )
    require(
        options["state_on_path"] != "auto" or parts.theta_first,
        "adm.state_on_path",
        "'auto' gates theta on the observation before zeta by the evaluations' SURE "
        "(adm.state_space=observation; theta on the latent has no SURE), got theta on "
        f"{parts.theta_space!r} with encoder {parts.encoder!r}",
    )
    if parts.bisim == "pairwise":  # c_r, c_s weigh the pairwise form only
        try:
            check_bisimulation_weights(cfg.bisim.c_r, cfg.bisim.c_s, cfg.optim.gamma)
        except ValueError as err:
            raise ConfigError(f"bisim.c_r/c_s: {err}") from None
    return parts


__all__ = ["CADIFF_THETA", "GRADIENT_TABLE", "THETA_OPTIONS_BEFORE", "VARIANTS", "checked_parts",
           "gradient_table", "parts_of", "theta_options", "variant_parts"]  # fmt: skip
