"""The gradient table: each loss of the composed agent reaches exactly the parameter groups
its row names, for every variant, both bisimulation forms, every ``zeta_grad`` and every
TorchRL loss behind the front-end (docs/method.md §4)."""

from __future__ import annotations

import pytest
import torch
from recipe_helpers import VARIANTS, agent_and_batch, tiny

from cadiff_torchrl import keys
from recipes.checks import ConfigError, validate

#: docs/method.md §4's table written out here, not read from the library: the front-end's
#: detaches and the optimiser's groups follow the library's table, so a change of that table
#: shows as a difference from this one.
TABLE = {
    "loss_qvalue": {"qvalue", "encoder"},
    "loss_actor": {"actor", "actor_encoder"},
    "loss_alpha": {"alpha"},
    "loss_adm_state": {"theta"},
    "loss_adm_reward": {"phi"},
    **{n: {"encoder"} for n in ("loss_bisim_state", "loss_bisim_reward", "loss_bisim_pairwise")},
    "loss_bisim": {"encoder"},
    "loss_transition": {"encoder", "dbc_transition"},
    "loss_reward": {"encoder", "dbc_transition", "dbc_reward"},
}


def gradient_table(zeta_grad: str) -> dict[str, set[str]]:
    """``critic``: zeta trained by the critic alone; ``bisim``: by everything but the critic."""
    drop = {"both": set(), "critic": set(TABLE) - {"loss_qvalue"}, "bisim": {"loss_qvalue"}}
    return {n: g - {"encoder"} if n in drop[zeta_grad] else g for n, g in TABLE.items()}


#: every variant at the defaults (cadiff's: the Kalman step before zeta) and cadiff on the
#: latent, then the other bisimulation form and zeta_grad settings
GRADIENT_CASES = [(v, "paper", "both") for v in (*VARIANTS, "cadiff_latent")] + [
    ("cadiff_latent", "pairwise", "both"),
    ("no_obs_denoise", "pairwise", "both"),
    ("no_reward_denoise", "pairwise", "both"),
    ("cadiff", "paper", "critic"),
    ("cadiff_latent", "paper", "critic"),
    ("cadiff_latent", "paper", "bisim"),
    ("cadiff_latent", "pairwise", "critic"),
    ("cadiff_latent", "pairwise", "bisim"),
    ("dbc", "paper", "bisim"),
]


@pytest.mark.parametrize(("variant", "form", "zeta_grad"), GRADIENT_CASES)
def test_each_loss_reaches_exactly_its_table_parameters(variant, form, zeta_grad, tmp_path):
    agent, batch = agent_and_batch(
        variant, tmp_path, f"bisim.form={form}", f"zeta_grad={zeta_grad}"
    )
    _check_gradient_table(agent, batch, variant, zeta_grad)


@pytest.mark.parametrize("algo", ["td3", "crossq"])
@pytest.mark.parametrize("variant", ["sac", "sac_encoder", "dbc", "cadiff", "cadiff_latent"])
def test_other_torchrl_losses_keep_the_gradient_table(algo, variant, tmp_path):
    """TD3Loss and CrossQLoss behind the front-end: their own loss entries (TD3 has no
    alpha), each reaching exactly its table groups; the other entries are detached."""
    agent, batch = agent_and_batch(variant, tmp_path, f"algo={algo}")
    losses = agent.loss(batch)
    rl = {n for n in losses.keys() if n in ("loss_qvalue", "loss_actor", "loss_alpha")}  # noqa: SIM118
    assert rl == ({"loss_qvalue", "loss_actor"} | ({"loss_alpha"} if algo == "crossq" else set()))
    assert ("alpha" in agent.module_groups()) == (algo == "crossq")
    _check_gradient_table(agent, batch, variant, "both")


@pytest.mark.parametrize("form", ["paper", "pairwise"])
def test_tweedie_sampler_with_term_b_alone_keeps_the_gradient_table(form, tmp_path):
    agent, batch = agent_and_batch(
        "cadiff_latent",
        tmp_path,
        f"bisim.form={form}",
        "adm.sampler=tweedie",
        "adm.term_a_weight=0",
    )
    assert agent.theta.sampler == agent.phi.sampler == "tweedie"
    assert agent.frontend.adm_state_loss.term_a_weight == 0.0
    assert agent.frontend.bisim_loss._end(agent.theta) == agent.theta.delta > 0  # stop above delta
    _check_gradient_table(agent, batch, "cadiff_latent", "both")


def _check_gradient_table(agent, batch, variant: str, zeta_grad: str) -> None:
    """Each loss alone, back-propagated the way the update does (``CaDiffLoss.backward``), puts a
    non-zero gradient on exactly the groups of its table row."""
    table = gradient_table(zeta_grad)
    groups = agent.module_groups()
    losses = agent.loss(batch)
    assert losses.keys(), "no loss computed"
    for name, value in losses.items():
        assert torch.isfinite(value), name
        if not name.startswith("loss_"):
            assert not value.requires_grad, name  # diagnostics are detached
            continue
        agent.zero_grad(set_to_none=True)
        agent.loss.backward(losses, weights={name: 1.0}, retain_graph=True)
        reached = {
            group
            for group, ps in groups.items()
            if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
        }
        assert reached == table[name] & set(groups), (variant, name, reached)


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_a_separate_actor_encoder_is_trained_by_the_actor_loss_alone(algo, tmp_path):
    """``network.separate_encoders``: the actor reads its own encoder's latent, which only the
    actor loss trains; the critic's encoder only the critic loss (pomdp-baselines' separate
    RNNs); acting runs the actor's encoder."""
    agent, batch = agent_and_batch(
        "sac_encoder", tmp_path, f"algo={algo}", "network.separate_encoders=true"
    )
    front = agent.frontend
    assert front.actor_key == keys.ACTOR_LATENT != front.out_key
    assert "actor_encoder" in agent.module_groups()
    first, second, *_ = agent.policy().module  # acting runs both encoders
    assert first is front.encoder and second is front.actor_encoder
    _check_gradient_table(agent, batch, "sac_encoder", "both")
    with pytest.raises(ConfigError, match=r"network\.separate_encoders"):
        validate(tiny(tmp_path, "cadiff", "network.separate_encoders=true"))


def test_a_run_with_separate_encoders_acts_stores_and_resumes_its_state(tmp_path):
    """The recipe end to end (TD3, the pomdp-baselines shape): acting carries both encoders'
    states, the buffer stores neither, the actor's encoder is checkpointed."""
    from recipes.sac_cadiff import Trainer

    trainer = Trainer(tiny(tmp_path, "sac_encoder", "algo=td3", "network.separate_encoders=true"))
    trainer.run()
    stored = trainer.buffer[:]
    for key in (keys.ACTOR_LATENT, keys.ACTOR_STATE, keys.RECURRENT_STATE, keys.LATENT):
        assert key not in stored.keys(True), key
    assert any(k.startswith("loss.frontend.actor_encoder.") for k in trainer.agent.state_dict())


@pytest.mark.parametrize("variant", ["cadiff", "cadiff_latent", "dbc", "sac_encoder"])
def test_the_optimiser_steps_every_trained_parameter_once_by_its_table_group(variant, tmp_path):
    """``CaDiffLoss.param_groups``: one group per module group, each named in the table (the
    pairwise form's target encoder is no group: it follows zeta by a soft update)."""
    agent, _ = agent_and_batch(variant, tmp_path)
    optimizer = agent.optimizer
    stepped = [id(p) for g in optimizer.param_groups for p in g["params"]]
    trained = {id(p) for ps in agent.module_groups().values() for p in ps if p.requires_grad}
    assert len(stepped) == len(set(stepped)) and set(stepped) == trained
    names = [g["name"] for g in optimizer.param_groups]
    assert set(names) <= set().union(*TABLE.values()) and "qvalue" in names
    assert ("theta" in names) == variant.startswith("cadiff")
