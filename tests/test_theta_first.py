"""theta on the observation before a recurrent zeta, guided by the window of steps before t
(``AgentSpec(theta_space="observation")``, ``DenoiserSpec(guidance="window")``), built by the
library's builder in front of TorchRL's SACLoss on a real env."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import SACLoss

from cadiff_torchrl import (
    AgentSpec,
    DenoiserSpec,
    build_cadiff,
    build_replay_buffer,
    keys,
    make_env,
)
from cadiff_torchrl.envs.previous_window import PreviousWindow, window_from_trajectory
from cadiff_torchrl.modules.kalman import KalmanStep

NOISE = 0.3


def _env(transforms=(), seed: int = 0):
    env = make_env("Pendulum-v1", pomdp="P", obs_noise=NOISE, reward_noise=NOISE, seed=seed)
    for transform in transforms:
        env.append_transform(transform)
    return env


def _spec(**theta) -> AgentSpec:
    return AgentSpec(
        theta_space="observation",
        theta=DenoiserSpec(guidance="window", window=3, on_path=True, hidden=32, **theta),
        bisim=None,
        burn_in=4,
        block_targets=4,
        latent_dim=8,
        encoder_hidden=16,
    )


def _sac(env):
    act_dim = env.action_spec.shape[-1]

    def make(state_key, state_dim, actor_key):
        net = nn.Sequential(MLP(in_features=state_dim, out_features=2 * act_dim, num_cells=[32]),
                            NormalParamExtractor())  # fmt: skip
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=[state_key], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            spec=env.action_spec,
            distribution_class=TanhNormal,
        )
        q = MLP(in_features=state_dim + act_dim, out_features=1, num_cells=[32])
        return SACLoss(actor, ValueOperator(q, in_keys=[state_key, "action"]))

    return make


@pytest.fixture(scope="module")
def built():
    torch.manual_seed(0)
    probe = _env()
    obs_dim, act_dim = probe.observation_spec[keys.OBSERVATION].shape[-1], 1
    spec = _spec()
    loss = build_cadiff(spec, obs_dim, act_dim, _sac(probe), obs_noise_std=NOISE)
    # a score network that depends on its input (the zero init makes theta the identity)
    nn.init.normal_(loss.frontend.theta.network.out.weight, std=0.1)
    env = _env(loss.frontend.env_transforms(act_dim))
    policy = loss.frontend.policy(loss.rl_loss.actor_network)
    with torch.no_grad():
        data = env.rollout(60, policy, break_when_any_done=False)
    return spec, loss, data


def test_previous_window_holds_the_steps_before_t_only():
    env = _env([PreviousWindow(window=3)])
    check_env_specs(env)
    data = env.rollout(8)
    is_init = torch.zeros(8, dtype=torch.bool)
    is_init[0] = True
    expected = window_from_trajectory(data["observation"], data["action"], is_init, window=3)
    assert torch.equal(data[keys.PREV_WINDOW], expected)
    rows = data[keys.PREV_WINDOW].reshape(8, 3, -1)
    assert torch.equal(rows[0], torch.zeros_like(rows[0]))  # nothing before the reset
    # the last row at t is (o_{t-1}, a_{t-1}, 1): never o_t itself
    assert torch.equal(rows[1:, -1, :2], data["observation"][:-1])
    assert torch.equal(rows[1:, -1, 2:3], data["action"][:-1])
    assert not torch.equal(rows[1:, -1, :2], data["observation"][1:])


def test_previous_window_steps_in_a_parallel_env():
    env = ParallelEnv(2, partial(_env, [PreviousWindow(window=2)]))
    try:
        data = env.rollout(5)
        assert torch.equal(data["next", keys.PREV_WINDOW][:, :-1], data[keys.PREV_WINDOW][:, 1:])
    finally:
        env.close()


def test_acting_runs_theta_then_zeta_on_its_output(built):
    spec, loss, data = built
    frontend = loss.frontend
    assert frontend.theta_first and frontend.out_key == keys.LATENT
    assert spec.state_key == keys.LATENT
    assert frontend.encoder.in_keys[0] == keys.STATE_DENOISED
    modules = list(frontend.policy(loss.rl_loss.actor_network).module)
    thetas = [i for i, m in enumerate(modules) if getattr(m, "theta", None) is frontend.theta]
    assert thetas and thetas[0] < modules.index(frontend.encoder)
    moved = (data[keys.STATE_DENOISED] - data[keys.OBSERVATION]).abs().mean()
    assert moved > 1e-3  # theta changes what zeta reads


def test_an_update_recomputes_what_acting_denoised_and_encoded(built):
    spec, loss, data = built
    frontend = loss.frontend
    buffer = build_replay_buffer(spec, 1000, batch_size=8)
    buffer.store(data)
    stored = buffer.storage[:]
    assert (keys.NEXT, keys.PREV_WINDOW) not in stored.keys(True, True)  # rebuilt from the root
    assert keys.STATE_DENOISED not in stored.keys(True, True)
    # the whole rollout as one block: the update's theta and zeta equal acting's
    block = stored.reshape(1, -1)[:, :40]
    acting = data[:40]
    with torch.no_grad():
        denoised = frontend.denoised_observations(block)
        torch.testing.assert_close(denoised[keys.STATE_DENOISED][0], acting[keys.STATE_DENOISED])
        torch.testing.assert_close(
            denoised[keys.NEXT, keys.STATE_DENOISED][0, :-1], acting[keys.STATE_DENOISED][1:]
        )
        _, s_t, s_next = frontend.encoder.replay(denoised)
    burn_in = spec.burn_in  # the update's zeta starts burn_in rows back from a zero state
    assert s_t.shape == (40 - burn_in, spec.latent_dim)
    assert s_next is not None and torch.isfinite(s_next).all()


def test_the_adm_loss_trains_theta_on_noisy_observations_only(built):
    spec, loss, data = built
    buffer = build_replay_buffer(spec, 1000, batch_size=8)
    buffer.store(data)
    td = loss(buffer.sample_batch())
    groups = loss.module_groups()
    for name in ("loss_adm_state", "loss_qvalue"):
        for p in (p for ps in groups.values() for p in ps):
            p.grad = None
        td.get(name).backward(retain_graph=True)
        reached = {g for g, ps in groups.items() if any(p.grad is not None for p in ps)}
        assert reached == set(loss.frontend.table[name]) & set(groups), name
    assert "theta" not in loss.frontend.table["loss_qvalue"]  # nothing RL trains theta


def test_the_spec_refuses_what_theta_first_cannot_be():
    with pytest.raises(ValueError, match="theta_space"):
        AgentSpec(theta_space="observation", theta=DenoiserSpec(), bisim="paper")
    with pytest.raises(ValueError, match="recurrent"):
        AgentSpec(encoder="window", theta_space="observation", theta=DenoiserSpec(), bisim=None)
    with pytest.raises(ValueError, match="window"):
        AgentSpec(theta=DenoiserSpec(guidance="window"), bisim=None)


def test_the_kalman_step_gain_is_the_wiener_gain_of_a_known_prior():
    """o ~ N(0, s^2), o_tilde = o + sigma eps, a predictor that knows nothing (mu = 0): the
    held-out residual variance is s^2 + sigma^2, so K = s^2 / (s^2 + sigma^2) and the
    estimate's squared error is s^2 sigma^2 / (s^2 + sigma^2) per dimension."""
    torch.manual_seed(0)
    s, sigma, n = torch.tensor([1.0, 0.5]), 0.5, 200_000
    step = KalmanStep(x_dim=2, guidance_dim=3, noise_std=sigma)
    last = step.network.net[-1]
    nn.init.zeros_(last.weight), nn.init.zeros_(last.bias)  # mu = 0 whatever the guidance
    clean = torch.randn(n, 2) * s
    noisy = clean + sigma * torch.randn(n, 2)
    guidance = torch.randn(n, 3)
    assert torch.equal(step.denoise(noisy, guidance), noisy)  # uncalibrated: the identity
    gain = step.calibrate(noisy, guidance)
    expected = s**2 / (s**2 + sigma**2)
    torch.testing.assert_close(gain, expected, rtol=0.02, atol=0)
    mse = (step.denoise(noisy, guidance) - clean).pow(2).mean(0)
    torch.testing.assert_close(mse, s**2 * sigma**2 / (s**2 + sigma**2), rtol=0.02, atol=0)
    # a predictor no better than the noise gets no weight
    step.residual_var.fill_(float("nan"))
    assert torch.equal(step.calibrate(guidance[:, :2] * 0.1, guidance), torch.zeros(2))


def test_the_kalman_step_in_theta_s_place_trains_its_predictor_and_calibrates():
    torch.manual_seed(0)
    probe = _env()
    obs_dim = probe.observation_spec[keys.OBSERVATION].shape[-1]
    spec = _spec(kind="kalman")
    loss = build_cadiff(spec, obs_dim, 1, _sac(probe), obs_noise_std=NOISE)
    frontend = loss.frontend
    assert isinstance(frontend.theta, KalmanStep) and frontend.theta_first
    env = _env(frontend.env_transforms(1))
    with torch.no_grad():
        data = env.rollout(
            60, frontend.policy(loss.rl_loss.actor_network), break_when_any_done=False
        )
    step = frontend.theta
    with torch.no_grad():  # the gain from these steps' residuals (noise std in normalised units)
        residual = data[keys.OBSERVATION] - step.network(data[keys.PREV_WINDOW])
        prior = (residual.pow(2).mean(0) - NOISE**2).clamp_min(0)
    logged = frontend.calibrate(data)
    torch.testing.assert_close(step.gain, prior / (prior + NOISE**2))
    assert logged["kalman_gain"] == pytest.approx(float(step.gain.mean()))
    buffer = build_replay_buffer(spec, 1000, batch_size=8)
    buffer.store(data)
    td = loss(buffer.sample_batch())
    assert "adm_low_step_mse_state" not in td and td["kalman_gain"] == frontend.theta.gain.mean()
    td["loss_adm_state"].backward()
    assert all(p.grad is not None for p in frontend.theta.network.parameters())
    assert all(p.grad is None for p in frontend.encoder.parameters())


def test_the_recipe_config_maps_onto_theta_first_field_by_field():
    from recipes.config import compose
    from recipes.errors import ConfigError
    from recipes.sac_cadiff import make_config
    from recipes.settings import resolve_run

    run = resolve_run(compose(["+method=theta_obs_window"]))
    spec = run.spec
    assert spec.theta_first and spec.theta_space == "observation" and spec.bisim is None
    assert (spec.theta.guidance, spec.theta.window, spec.theta.kind) == ("window", 4, "diffusion")
    assert run.settings["theta.before_encoder"] and run.settings["theta.on_path"]
    kalman = resolve_run(compose(["+method=theta_obs_kalman"]))
    assert kalman.spec.theta.kind == "kalman" and kalman.settings["theta.objective"] == "kalman"
    refused = [  # the default cadiff's theta is on the observation
        ("adm.state_space", ["bisim.form=pairwise"]),  # the pairwise form reads latents
        ("adm.state_space", ["network.encoder=window"]),  # a theta-first zeta is recurrent
        ("adm.guidance", ["adm.state_space=latent", "adm.guidance=window"]),
        ("adm.state_denoiser", ["adm.state_space=latent", "adm.state_denoiser=kalman"]),
    ]
    for field, overrides in refused:
        with pytest.raises(ConfigError, match=field):
            resolve_run(make_config("default", overrides))


def test_the_gate_puts_theta_first_on_the_path_by_the_last_evaluation_s_sure(tmp_path):
    """``adm.state_on_path=auto``: off until the first evaluation, then on while that
    evaluation's SURE ratio is below 1; acting and the update follow the switch."""
    import csv

    from recipe_helpers import tiny

    from recipes.sac_cadiff import main

    method = ["adm.state_space=observation", "adm.guidance=window", "adm.state_on_path=auto"]
    main(tiny(tmp_path, "no_bisim", *method))
    (run,) = tmp_path.glob("no_bisim_tobs_gated_w4_*")

    def curve(name):
        with open(run / "scalars" / "eval" / f"{name}.csv") as f:
            return [float(row[1]) for row in csv.reader(f)]

    during, decided, sure = curve("theta_on_path"), curve("state_on_path"), curve("obs_sure_ratio")
    assert len(during) == 2 and during[0] == 0.0  # off until the first evaluation
    assert decided == [float(r < 1) for r in sure]  # each evaluation's SURE decides
    assert during[1] == decided[0]
    # off at the first: acting read the raw observation, but the clean-copy ratio is still
    # theta's own (the one SURE estimates), not the identity's 1
    assert curve("obs_mse_ratio")[0] != pytest.approx(1.0)


def test_gated_theta_copies_its_input_while_off(built):
    from cadiff_torchrl.acting import GatedTheta

    _, loss, data = built
    frontend = loss.frontend
    gated = GatedTheta(frontend)
    td = data[:5].exclude(keys.STATE_DENOISED)
    frontend.state_on_path = False
    try:
        out = gated(td.clone())
        assert torch.equal(out[keys.STATE_DENOISED], td[keys.OBSERVATION])
        assert torch.equal(
            frontend.denoised_observations(data[:5])[keys.STATE_DENOISED], data[:5]["observation"]
        )
    finally:
        frontend.state_on_path = True
    out = gated(td.clone())
    torch.testing.assert_close(out[keys.STATE_DENOISED], data[:5][keys.STATE_DENOISED])
