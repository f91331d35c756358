"""What each ``variant=`` switches on (SPEC §4 "Variants") and which parameters each loss trains.

One table, read by the builders and by the gradient-flow test.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VariantSpec:
    encoder: bool  # recurrent encoder zeta over the observation history
    state_denoiser: str | None  # "latent" (ADM on zeta's output), "raw" (on observations), None
    train_state_denoiser: bool  # L_State is optimised (False: theta is the identity, delta=0)
    reward_denoiser: bool  # phi is built (False: the critic sees the perturbed reward)
    train_reward_denoiser: bool
    bisim: str | None  # "cadiff", "dbc" or None
    asynchronous: bool = True  # ADM objective; False: plain (DMBP-style) diffusion from delta


VARIANT_SPECS: dict[str, VariantSpec] = {
    "cadiff": VariantSpec(True, "latent", True, True, True, "cadiff"),
    "sac": VariantSpec(False, None, False, False, False, None),
    "dmbp": VariantSpec(False, "raw", True, False, False, None, asynchronous=False),
    "dbc": VariantSpec(True, None, False, False, False, "dbc"),
    "no_bisim": VariantSpec(True, "latent", True, True, True, None),
    # theta / phi as the identity (delta = 0). The bisimulation terms that then vanish
    # identically are not computed (Agent._cadiff_bisim_terms; docs/recipe.md).
    "no_obs_denoise": VariantSpec(True, "latent", False, True, True, "cadiff"),
    "no_reward_denoise": VariantSpec(True, "latent", True, True, False, "cadiff"),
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
