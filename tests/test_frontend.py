"""CaDiffFrontEnd in front of a TorchRL loss built by hand (no recipe): the README's example."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import SACLoss

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    BisimulationLoss,
    DiffusionBisimulation,
    NoiseSchedule,
    ResidualMLPScoreNet,
    keys,
    make_encoder,
    make_env,
)
from cadiff_torchrl.frontend import CaDiffFrontEnd
from cadiff_torchrl.objectives.cadiff import CaDiffLoss, backward

OBS, ACT, LATENT, H = 2, 1, 8, 4


def _denoiser(x_dim: int, in_key: str, out_key: str) -> AsyncDiffusionDenoiser:
    net = ResidualMLPScoreNet(x_dim=x_dim, guidance_dim=LATENT + ACT, hidden_dim=32)
    torch.nn.init.normal_(net.out.weight, std=0.1)  # not the zero init: eps depends on x
    return AsyncDiffusionDenoiser(
        network=net,
        schedule=NoiseSchedule(num_steps=100),
        in_key=in_key,
        out_key=out_key,
        delta=5,
        sampler="tweedie",
    )


def _sac(in_key: str, spec) -> SACLoss:
    actor_net = nn.Sequential(MLP(in_features=LATENT, out_features=2 * ACT, num_cells=[32]),
                              NormalParamExtractor())  # fmt: skip
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[in_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
    )
    qvalue = ValueOperator(
        MLP(in_features=LATENT + ACT, out_features=1, num_cells=[32]), in_keys=[in_key, "action"]
    )
    return SACLoss(actor, qvalue, num_qvalue_nets=2)


@pytest.fixture(scope="module")
def parts():
    torch.manual_seed(0)
    env = make_env(
        "Pendulum-v1", pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=0,
        normalisation=((0.0, 0.0), (0.7, 0.7), 10.0),
    )  # fmt: skip
    zeta = make_encoder(OBS, ACT, hidden=16, latent_dim=LATENT, history=H)
    theta = _denoiser(LATENT, keys.LATENT, keys.STATE_DENOISED)
    phi = _denoiser(1, keys.REWARD, keys.REWARD_DENOISED)
    frontend = CaDiffFrontEnd(
        encoder=zeta,
        theta=theta,
        phi=phi,
        adm_state_loss=ADMLoss(theta),
        adm_reward_loss=ADMLoss(phi),
        bisim_loss=DiffusionBisimulation(BisimulationLoss(), theta, phi),
    )
    for transform in frontend.env_transforms(ACT):  # the window and theta's carried guidance
        env.append_transform(transform)
    check_env_specs(env)
    sac = _sac(frontend.out_key, env.action_spec)
    with torch.no_grad():
        data = env.rollout(40, frontend.policy(sac.actor_network), break_when_any_done=False)
    return frontend, sac, data.reshape(-1)


def test_a_torchrl_loss_reads_the_front_end_through_its_default_keys(parts):
    frontend, sac, batch = parts
    rl_batch, aux = frontend(batch)
    assert frontend.out_key == keys.STATE_DENOISED
    assert set(rl_batch.keys(True, True)) == {
        keys.STATE_DENOISED,
        keys.ACTION,
        (keys.NEXT, keys.STATE_DENOISED),
        (keys.NEXT, keys.REWARD),
        (keys.NEXT, keys.DONE),
        (keys.NEXT, keys.TERMINATED),
    }
    # the critic's reward is phi's output, not the perturbed reward
    assert not torch.equal(rl_batch[keys.NEXT, keys.REWARD], batch[keys.NEXT, keys.REWARD])
    out = sac(rl_batch)
    assert {"loss_actor", "loss_qvalue", "loss_alpha"} <= set(out.keys())
    assert {"loss_adm_state", "loss_adm_reward", "loss_bisim_state"} <= set(aux.keys())


def test_cadiff_loss_has_torchrl_s_update_shape_and_the_front_end_s_gradients(parts):
    """``loss(batch)`` then ``loss.backward(loss_td)``: the same gradients, bit for bit, as the
    front-end and SAC called apart with ``backward``; the actor loss reaches no encoder
    parameter; the bisimulation weight scales its terms."""
    frontend, sac, batch = parts
    params = [*frontend.parameters(), *sac.parameters()]

    def grads() -> list:
        out = [None if p.grad is None else p.grad.clone() for p in params]
        for p in params:
            p.grad = None
        return out

    loss = CaDiffLoss(frontend, sac, bisim_weight=2.0)
    torch.manual_seed(3)
    loss_td = loss(batch)
    loss.backward(loss_td)
    combined = grads()
    torch.manual_seed(3)
    rl_batch, aux = frontend(batch)
    losses = sac(rl_batch).update(aux)
    names = [n for n in losses.keys() if n.startswith("loss_")]  # noqa: SIM118
    weights = {n: 2.0 if n.startswith("loss_bisim") else 1.0 for n in names}
    actor = [p for p in sac.actor_network_params.values(True, True) if p.requires_grad]
    backward(losses, weights, actor)
    apart = grads()
    for a, b in zip(combined, apart, strict=True):
        assert (a is None and b is None) or torch.equal(a, b)
    loss.backward(loss(batch), weights={"loss_actor": 1.0})
    assert all(p.grad is None or not p.grad.any() for p in frontend.encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor)
    with pytest.raises(ValueError, match="bisim_weight"):
        CaDiffLoss(frontend, sac, bisim_weight=0)


@pytest.mark.parametrize("restricted", [True, False])
def test_backward_keeps_the_actor_loss_out_of_the_encoder(parts, restricted):
    """Through ``frontend.backward`` the actor loss trains the actor only; an ordinary
    backward of the same loss also reaches zeta (through the critic's input)."""
    frontend, sac, batch = parts
    rl_batch, _ = frontend(batch)
    losses = sac(rl_batch)
    actor = list(sac.actor_network_params.values(True, True))
    for p in [*frontend.parameters(), *actor]:
        p.grad = None
    if restricted:
        backward(losses, {"loss_actor": 1.0}, [p for p in actor if p.requires_grad])
    else:
        losses["loss_actor"].backward()
    zeta_grad = [p.grad for p in frontend.encoder.parameters()]
    reached = any(g is not None and g.abs().sum() > 0 for g in zeta_grad)
    assert reached is not restricted
    assert all(p.grad is not None for p in actor if p.requires_grad)


def test_the_readme_update_trains_every_part(parts):
    """``sac(rl_batch).update(aux)`` then ``backward``: zeta (critic and bisimulation), theta
    and phi (ADM), the actor and the critic all receive gradients."""
    frontend, sac, batch = parts
    rl_batch, aux = frontend(batch)
    losses = sac(rl_batch).update(aux)
    weights = {name: 1.0 for name in losses.keys() if name.startswith("loss_")}  # noqa: SIM118
    actor = [p for p in sac.actor_network_params.values(True, True) if p.requires_grad]
    for p in [*frontend.parameters(), *sac.parameters()]:
        p.grad = None
    backward(losses, weights, actor)
    for name, module in (("zeta", frontend.encoder), ("theta", frontend.theta.network),
                         ("phi", frontend.phi.network)):  # fmt: skip
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters()), name
    assert all(p.grad is not None for p in actor)
    critic = list(sac.qvalue_network_params.values(True, True))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in critic)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"zeta_grad": "encoder"}, "zeta_grad"),
        ({"noise_every": 0}, "noise_every"),
        ({"target_tau": 0.0}, "target_tau"),
        ({"whiten_reg": 0.0}, "whiten_reg"),
    ],
)
def test_bad_arguments_name_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=name):
        CaDiffFrontEnd(**kwargs)


def test_a_bisimulation_loss_needs_an_encoder_and_theta():
    theta = _denoiser(LATENT, keys.LATENT, keys.STATE_DENOISED)
    with pytest.raises(ValueError, match="needs an encoder"):
        CaDiffFrontEnd(bisim_loss=DiffusionBisimulation(BisimulationLoss(), theta))
    with pytest.raises(TypeError, match="theta must be an AsyncDiffusionDenoiser"):
        DiffusionBisimulation(BisimulationLoss(), None)  # type: ignore[arg-type]
    for kwargs, name in (
        ({"num_samples": 0}, "num_samples"),
        ({"generation_steps": 1.5}, "generation_steps"),
    ):
        with pytest.raises(ValueError, match=name):
            DiffusionBisimulation(BisimulationLoss(), theta, **kwargs)


def test_one_finiteness_check_per_update_and_the_checks_are_back_afterwards():
    from cadiff_torchrl._utils import check_finite, checked_once

    nan = torch.tensor([1.0, float("nan")])
    with pytest.raises(ValueError, match="batch contains NaN"), checked_once("batch", [nan]):
        pass
    with checked_once("batch", [torch.ones(2), torch.zeros(3, dtype=torch.long)]):
        check_finite("inner", nan)  # skipped: the inputs were checked on entry
    with pytest.raises(ValueError, match="inner contains NaN"):
        check_finite("inner", nan)  # and back on afterwards, also after an error
