"""theta before a recurrent zeta guided by zeta's own previous latent
(``DenoiserSpec(guidance="latent")``): acting carries ``z_{t-1}``, an update recomputes what
acting denoised from the stored latents, and with ``AgentSpec(theta_trains_zeta=True)`` the
learned Kalman step's predictor loss trains zeta (a self-predictive loss), on a real env in
front of TorchRL's SACLoss."""

from __future__ import annotations

import pytest
import torch
from test_theta_first import NOISE, _env, _sac

from cadiff_torchrl import AgentSpec, DenoiserSpec, build_cadiff, build_replay_buffer, keys


def _spec(**fields) -> AgentSpec:
    theta = DenoiserSpec(guidance="latent", kind="kalman", on_path=True, hidden=32)
    return AgentSpec(
        theta_space="observation", theta=theta, bisim=None, burn_in=4, block_targets=4,
        latent_dim=8, encoder_hidden=16, **fields,
    )  # fmt: skip


def _built(**fields):
    torch.manual_seed(0)
    probe = _env()
    obs_dim = probe.observation_spec[keys.OBSERVATION].shape[-1]
    spec = _spec(**fields)
    loss = build_cadiff(spec, obs_dim, 1, _sac(probe), obs_noise_std=NOISE)
    loss.frontend.theta.gain.fill_(0.5)  # a calibrated step: halfway to its prediction
    env = _env(loss.frontend.env_transforms(1))
    with torch.no_grad():
        data = env.rollout(
            60, loss.frontend.policy(loss.rl_loss.actor_network), break_when_any_done=False
        )
    return spec, loss, data


def test_acting_guides_theta_by_zetas_latent_of_the_step_before():
    spec, loss, data = _built()
    frontend = loss.frontend
    assert frontend.theta_guidance == "latent" and frontend.theta_first
    assert frontend.theta.in_keys[1:] == [keys.PREV_LATENT, keys.PREV_ACTION]
    prev = data[keys.PREV_LATENT]
    assert torch.equal(prev[0], torch.zeros(spec.latent_dim))  # nothing before the reset
    torch.testing.assert_close(prev[1:], data[keys.LATENT][:-1])
    with torch.no_grad():  # theta's output is mu(z_{t-1}, a_{t-1}) + K (o_t - mu)
        mu = frontend.theta.network(torch.cat([prev, data[keys.PREV_ACTION]], -1))
    torch.testing.assert_close(data[keys.STATE_DENOISED], mu + 0.5 * (data[keys.OBSERVATION] - mu))


def test_an_update_denoises_as_acting_did_from_the_stored_latents():
    spec, loss, data = _built()
    buffer = build_replay_buffer(spec, 1000, batch_size=8)
    buffer.store(data)
    block = buffer.storage[:].reshape(1, -1)[:, :40]
    with torch.no_grad():
        denoised = loss.frontend.denoised_observations(block)
    acting = data[:40][keys.STATE_DENOISED]
    close = {"atol": 2e-3, "rtol": 2e-3}  # the latents are stored in half precision
    torch.testing.assert_close(denoised[keys.STATE_DENOISED][0], acting, **close)
    torch.testing.assert_close(
        denoised[keys.NEXT, keys.STATE_DENOISED][0, :-1], acting[1:], **close
    )


@pytest.mark.parametrize("trains_zeta", [False, True])
def test_the_kalman_predictor_trains_zeta_only_when_the_spec_says(trains_zeta):
    """theta's loss reaches theta alone, or theta and zeta (written out here, not read from
    the library's table); the critic's loss reaches zeta either way and never theta."""
    spec, loss, data = _built(theta_trains_zeta=trains_zeta)
    assert ("encoder" in spec.gradient_table["loss_adm_state"]) == trains_zeta
    buffer = build_replay_buffer(spec, 1000, batch_size=8)
    buffer.store(data)
    td = loss(buffer.sample_batch())
    groups = loss.module_groups()
    expected = {"loss_adm_state": {"theta"} | ({"encoder"} if trains_zeta else set()),
                "loss_qvalue": {"qvalue", "encoder"}}  # fmt: skip
    for name, groups_reached in expected.items():
        loss.zero_grad(set_to_none=True)
        td.get(name).backward(retain_graph=True)
        reached = {
            g
            for g, ps in groups.items()
            if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
        }
        assert reached == groups_reached, name


def test_the_spec_refuses_latent_guidance_where_there_is_no_zeta_before():
    theta = DenoiserSpec(guidance="latent", kind="kalman")
    with pytest.raises(ValueError, match=r"theta\.guidance"):
        AgentSpec(theta_space="observation", theta=theta, bisim=None, encoder=None)
    window = DenoiserSpec(guidance="window", kind="kalman")
    with pytest.raises(ValueError, match="theta_trains_zeta"):
        AgentSpec(theta_space="observation", theta=window, bisim=None, theta_trains_zeta=True)


def test_a_run_logs_the_predictor_s_gradient_into_zeta(tmp_path):
    """The recipe's method trains and names its run; the gradient monitor sees theta's loss
    reach zeta (the run's grad_zeta/loss_adm_state), beside the critic's."""
    from recipe_helpers import tiny

    from recipes.presets import DENOISERS
    from recipes.sac_cadiff import main

    adm = DENOISERS["theta_obs_kalman_latent_zeta_gated"]["adm"]
    summary = main(tiny(tmp_path, "no_bisim", *[f"adm.{k}={v}" for k, v in adm.items()]))
    (run,) = tmp_path.glob("no_bisim_tobs_kalman_gated_zlz_*")
    assert summary["train/grad_zeta/loss_adm_state"] > 0
    assert summary["train/grad_zeta/loss_qvalue"] > 0
    assert (run / "scalars" / "eval" / "obs_information_ratio.csv").is_file()
