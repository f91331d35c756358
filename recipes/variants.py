"""What each ``variant=`` switches on (SPEC §4 "Variants") and which parameters each loss trains.

One table, read by the builders and by the gradient-flow test.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VariantSpec:
    """What a variant switches on; the defaults are the full CaDiff agent."""

    encoder: bool = True  # recurrent encoder zeta over the observation history
    state_denoiser: str | None = "latent"  # "latent" (ADM on zeta's output), "raw" (on obs), None
    train_state_denoiser: bool = True  # L_State is optimised (False: theta is the identity)
    reward_denoiser: bool = True  # phi is built (False: the critic sees the perturbed reward)
    train_reward_denoiser: bool = True  # L_Rew is optimised (False: phi is the identity)
    bisim: str | None = "cadiff"  # "cadiff", "dbc" or None
    asynchronous: bool = True  # ADM objective; False: plain (DMBP-style) diffusion from delta


_NOTHING = dict(
    encoder=False,
    state_denoiser=None,
    train_state_denoiser=False,
    reward_denoiser=False,
    train_reward_denoiser=False,
    bisim=None,
)

VARIANT_SPECS: dict[str, VariantSpec] = {
    "cadiff": VariantSpec(),
    "sac": VariantSpec(**_NOTHING),
    "dmbp": VariantSpec(
        **{**_NOTHING, "state_denoiser": "raw", "train_state_denoiser": True}, asynchronous=False
    ),
    "dbc": VariantSpec(**{**_NOTHING, "encoder": True, "bisim": "dbc"}),
    "no_bisim": VariantSpec(bisim=None),
    # theta / phi as the identity (delta = 0). The bisimulation terms that then vanish
    # identically are not computed (Agent._cadiff_bisim_terms; docs/recipe.md).
    "no_obs_denoise": VariantSpec(train_state_denoiser=False),
    "no_reward_denoise": VariantSpec(train_reward_denoiser=False),
}

#: SPEC §4 gradient table: loss entry -> the module groups it may reach.
GRADIENT_TABLE: dict[str, frozenset[str]] = {
    "loss_qvalue": frozenset({"qvalue", "encoder"}),
    "loss_actor": frozenset({"actor"}),
    "loss_alpha": frozenset({"alpha"}),
    "loss_adm_state": frozenset({"theta"}),
    "loss_adm_reward": frozenset({"phi"}),
    "loss_bisim_state": frozenset({"encoder"}),
    "loss_bisim_reward": frozenset({"encoder"}),
    # DBC (Zhang et al. 2021): the metric and the model losses shape the encoder too.
    "loss_bisim": frozenset({"encoder"}),
    "loss_transition": frozenset({"encoder", "dbc_transition"}),
    "loss_reward": frozenset({"encoder", "dbc_transition", "dbc_reward"}),
}
