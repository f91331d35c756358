"""The library's one description of an agent (``AgentSpec``) and its builder: the recipe's
config maps onto it, the builder makes exactly the parts it names, and a bad spec is
refused naming the field."""

from __future__ import annotations

import pytest
from recipe_helpers import VARIANTS, build_agent, tiny

from cadiff_torchrl import AgentSpec, DenoiserSpec, build_cadiff, keys
from recipes.sac_cadiff import make_config
from recipes.settings import agent_spec


def test_the_default_spec_is_the_recipes_cadiff_on_the_latent():
    """``AgentSpec()`` is the recipe's ``method=cadiff_latent``; the recipe's default cadiff is
    it with the learned Kalman step on the observation in theta's place, gated, and no
    bisimulation (the paper form samples latents)."""
    assert agent_spec(make_config("default", method="cadiff_latent")) == AgentSpec()
    kalman = DenoiserSpec(on_path="auto", guidance="window", kind="kalman")
    default = AgentSpec(theta_space="observation", theta=kalman, bisim=None)
    assert agent_spec(make_config("default")) == default
    paper = agent_spec(make_config("paper"))
    assert paper.zeta_grad == "bisim" and paper.theta is not None and paper.phi is not None
    assert paper.theta.on_path and paper.phi.on_path and paper.theta.delta == 2
    assert paper.theta.network == "unet" and paper.theta.sampler == "ddpm"


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_agent_builds_exactly_the_parts_its_spec_names(tmp_path, variant):
    agent = build_agent(tiny(tmp_path, variant))
    spec, frontend = agent.spec, agent.frontend
    assert (frontend.encoder is None) == (spec.encoder is None)
    assert (frontend.theta is None) == (spec.theta is None)
    assert (frontend.phi is None) == (spec.phi is None)
    assert frontend.out_key == spec.state_key
    assert (frontend.bisim_loss is None) == (spec.bisim is None)
    assert tuple(n for n in agent.loss.weights(spec.bisim_terms)) == spec.bisim_terms
    assert agent.table == spec.gradient_table
    if spec.theta is not None:
        space = {"latent": keys.LATENT, "observation": keys.OBSERVATION}[spec.theta_space]
        assert frontend.theta.in_keys[0] == space


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        (dict(encoder=None), "theta_space"),  # theta on the latent needs zeta
        (dict(theta=None), "theta_space"),  # theta_space says latent, no theta
        (dict(theta=None, theta_space=None), "bisim"),  # the paper form reads theta's samples
        (dict(zeta_grad="actor"), "zeta_grad"),
        (dict(encoder=None, theta=None, theta_space=None), "bisim"),
    ],
)
def test_a_bad_spec_is_refused_naming_the_field(fields, named):
    with pytest.raises(ValueError, match=f"^{named}"):
        AgentSpec(**fields)


def test_build_cadiff_calls_the_rl_loss_on_the_spec_s_state():
    """Without an encoder the RL loss reads theta's denoised observation (DMBP's layout)."""
    from torchrl.objectives import LossModule

    seen = []

    def rl_loss(state_key, state_dim, actor_key):
        seen.append((state_key, state_dim, actor_key))
        return LossModule()

    spec = AgentSpec(
        encoder=None,
        theta_space="observation",
        theta=DenoiserSpec(delta="auto", on_path=True, asynchronous=False),
        phi=None,
        bisim=None,
    )
    loss = build_cadiff(spec, 3, 1, rl_loss, obs_noise_std=[0.1, 0.2, 0.3])
    assert seen == [(keys.STATE_DENOISED, 3, None)]
    assert loss.frontend.theta.delta > 0  # "auto" from the known std's mean


#: What each variant's RL loss reads by default: theta's s_hat only where theta sits on the
#: path (DMBP's raw-observation theta is that denoising), else zeta's s_tilde, else the
#: observation.
READS = {
    "cadiff": keys.LATENT,
    "sac": keys.OBSERVATION,
    "dmbp": keys.STATE_DENOISED,
    "dbc": keys.LATENT,
    "sac_encoder": keys.LATENT,
    "no_bisim": keys.LATENT,
    "no_obs_denoise": keys.LATENT,
    "no_reward_denoise": keys.LATENT,
}


def test_each_variant_s_rl_loss_reads_the_state_it_should():
    assert set(READS) == set(VARIANTS)
    for variant, key in READS.items():
        assert agent_spec(make_config("default", [f"variant={variant}"])).state_key == key
    on_path = make_config("default", ["adm.state_on_path=true"], method="cadiff_latent")
    assert agent_spec(on_path).state_key == keys.STATE_DENOISED
    assert agent_spec(make_config("paper")).state_key == keys.STATE_DENOISED
    no_denoise = make_config("default", ["variant=no_obs_denoise", "adm.state_on_path=true"])
    assert agent_spec(no_denoise).state_key == keys.LATENT  # theta, a generator only
