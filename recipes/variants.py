"""What each ``variant=`` switches on (docs/method.md §4) and which parameters each loss trains.

The one place a variant is given meaning: builders, the agent and the gradient-flow test
read :func:`components`; which parameters each loss trains is the library's gradient table
(``cadiff_torchrl.spec``), re-exported here for the recipe's readers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cadiff_torchrl import check_bisimulation_weights
from cadiff_torchrl.spec import GRADIENT_TABLE, gradient_table
from recipes.errors import ConfigError, require


@dataclass(frozen=True)
class VariantSpec:
    """What a variant switches on; the defaults are the full CaDiff agent."""

    encoder: bool = True  # recurrent encoder zeta over the observation history
    state_denoiser: str | None = "latent"  # "latent" (ADM on zeta's output), "raw" (on obs), None
    denoise_state: bool = True  # theta on the acting / critic path (False: identity)
    reward_denoiser: bool = True  # phi denoises the critic's reward
    bisim: str | None = "cadiff"  # "cadiff", "dbc" or None
    asynchronous: bool = True  # ADM objective; False: plain (DMBP-style) diffusion from delta


_NOTHING: dict[str, Any] = dict(
    encoder=False, state_denoiser=None, reward_denoiser=False, bisim=None
)

VARIANT_SPECS: dict[str, VariantSpec] = {
    "cadiff": VariantSpec(),
    "sac": VariantSpec(**_NOTHING),
    "dmbp": VariantSpec(**{**_NOTHING, "state_denoiser": "raw"}, asynchronous=False),
    "dbc": VariantSpec(**{**_NOTHING, "encoder": True, "bisim": "dbc"}),
    # recurrent SAC: the same encoder, trained by the critic only (isolates the encoder)
    "sac_encoder": VariantSpec(**{**_NOTHING, "encoder": True}),
    "no_bisim": VariantSpec(bisim=None),
    # theta kept only as the bisimulation's generative model (delta 0 on the path)
    "no_obs_denoise": VariantSpec(denoise_state=False),
    "no_reward_denoise": VariantSpec(reward_denoiser=False),
}


@dataclass(frozen=True)
class Components:
    """The parts one (variant, bisimulation form) builds.

    Attributes:
        encoder: zeta's kind, ``"recurrent"`` or ``"window"`` (``network.encoder``), or None.
        theta: ``"latent"``, ``"raw"`` or None.
        denoise_state: theta denoises on the path (False: ``delta = 0``, a generator only).
        phi: the reward denoiser exists.
        bisim: ``"paper"``, ``"pairwise"``, ``"dbc"`` or None.
        bisim_terms: the loss entries the bisimulation loss adds.
        asynchronous: ADM objective (False: plain diffusion, DMBP).
    """

    encoder: str | None
    theta: str | None
    denoise_state: bool
    phi: bool
    bisim: str | None
    bisim_terms: tuple[str, ...]
    asynchronous: bool


def components_of(cfg) -> Components:
    """The parts the run of ``cfg`` builds (its variant, ``bisim.form`` and
    ``network.encoder``): what the agent resolves once and its builders receive."""
    return components(cfg.variant, cfg.bisim.form, cfg.network.encoder)


def components(variant: str, form: str, encoder: str = "recurrent") -> Components:
    """Resolve ``variant`` with ``bisim.form`` (``"paper"`` or ``"pairwise"``) and the
    encoder kind (``"recurrent"`` or ``"window"``).

    In the paper form the target is guided by ``s_hat_t`` and the prediction by
    ``zeta(o_t)``: with theta the identity (``no_obs_denoise``) the two are equal and both
    terms vanish identically, so that variant then needs neither theta nor a bisimulation
    loss. The pairwise form uses theta's predictions whatever theta does on the path.
    """
    spec = VARIANT_SPECS[variant]
    bisim: str | None = spec.bisim
    if bisim == "cadiff":
        bisim = form if (form == "pairwise" or spec.denoise_state) else None
    theta = spec.state_denoiser if (spec.denoise_state or bisim == "pairwise") else None
    terms: tuple[str, ...] = ()
    if bisim == "paper":
        terms = (
            ("loss_bisim_state", "loss_bisim_reward")
            if spec.reward_denoiser
            else ("loss_bisim_state",)
        )
    elif bisim == "pairwise":
        terms = ("loss_bisim_pairwise",)
    elif bisim == "dbc":
        terms = ("loss_bisim", "loss_transition", "loss_reward")
    return Components(
        encoder=encoder if spec.encoder else None,
        theta=theta,
        denoise_state=spec.denoise_state,
        phi=spec.reward_denoiser,
        bisim=bisim,
        bisim_terms=terms,
        asynchronous=spec.asynchronous,
    )


def checked_components(cfg) -> Components:
    """:func:`components_of`, checked against the config fields the parts read (the recurrent
    encoder's blocks, a separate actor encoder, what trains zeta, the pairwise weights);
    :class:`~recipes.errors.ConfigError` names the field."""
    parts = components_of(cfg)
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
    if parts.bisim == "pairwise":  # c_r, c_s weigh the pairwise form only
        try:
            check_bisimulation_weights(cfg.bisim.c_r, cfg.bisim.c_s, cfg.optim.gamma)
        except ValueError as err:
            raise ConfigError(f"bisim.c_r/c_s: {err}") from None
    return parts


__all__ = ["GRADIENT_TABLE", "VARIANT_SPECS", "Components", "checked_components", "components",
           "components_of", "gradient_table"]  # fmt: skip
