"""recipes/settings.py: what a config resolves to. ``preset=paper`` is the paper's Table II and
Algorithm 1 field by field; an override changes only the settings it names; our defaults keep
the denoisers off the RL path; a run with nothing to denoise says so."""

from __future__ import annotations

import re
import warnings

import pytest
import torch
from recipe_helpers import PENDULUM, agent_and_batch, build_agent, tiny

from cadiff_torchrl import NoiseSchedule, UNet1DScoreNet, keys
from recipes.builders import build_env
from recipes.sac_cadiff import Trainer, make_config
from recipes.settings import ESTIMATED, resolve

#: The paper's CaDiff: Table II, Algorithm 1, eq. (12) (docs/method.md §6).
PAPER = {
    "variant": "cadiff",
    "algo": "sac",
    "collector.total_frames": 600_000,  # "number of training iterates: 600" (thousand)
    "buffer.size": 1_000_000,
    "buffer.batch_size": 64,
    "optim.gamma": 0.99,
    "optim.tau": 0.005,
    "optim.lr": 3e-4,  # policy, value, entropy, ADM and bisimulation: one rate for every group
    "optim.target_entropy": 0.2,  # as printed
    "optim.max_grad_norm": None,  # the paper clips nothing
    "zeta.trained_by": ("loss_bisim_state", "loss_bisim_reward"),  # Alg. 1: not the critic
    "theta.input": "latent",
    "theta.objective": "adm",
    "theta.network": "unet",
    "theta.delta": 2,  # "noise intensity of observation and reward: 2"
    "theta.noise_estimate": False,
    "theta.whiten": False,
    "theta.sampler": "ddpm",  # the reverse process from x^delta
    "theta.sampling_steps": 2,  # delta steps: delta -> 0
    "theta.on_path": True,
    "phi.network": "unet",
    "phi.delta": 2,
    "phi.sampler": "ddpm",
    "phi.sampling_steps": 2,
    "phi.on_path": True,
    "adm.num_steps": 500,
    "adm.schedule": "linear",
    "adm.guidance_dropout": 0.5,  # CFG with p = 1/2
    "adm.k0": 1,
    "adm.term_a_weight": 1.0,  # eq. (8) + eq. (10), unweighted
    "bisim.form": "paper",
    "bisim.state_weight": 0.5,  # L_BS = 1/2 E[W]
    "bisim.reward_weight": 0.5,  # L_BR = 1/2 E[W]
    "bisim.weight": 1.0,
}


def test_paper_preset_is_table_ii_and_algorithm_1_field_by_field():
    resolved = resolve(make_config("paper"))
    wrong = {k: (resolved.get(k, "<absent>"), v) for k, v in PAPER.items() if resolved.get(k) != v}
    assert not wrong, f"(resolved, paper): {wrong}"


def test_paper_preset_builds_what_it_resolves_to(tmp_path):
    cfg = tiny(tmp_path, "cadiff", *_paper_overrides())
    agent = build_agent(cfg)
    front = agent.frontend
    for den in (agent.theta, agent.phi):
        assert isinstance(den.network, UNet1DScoreNet)
        assert den.delta == 2 and den.sampler == "ddpm" and den.num_sampling_steps == 2
        assert den.schedule.num_steps == 500
    assert not agent.theta.whitened and front.noise_estimator is None
    assert front.state_on_path and front.reward_on_path and front.out_key == keys.STATE_DENOISED
    assert agent.table["loss_qvalue"] == {"qvalue"}  # the critic does not train zeta
    bisim = front.bisim_loss.loss  # the paper form, on theta's and phi's samples
    assert (bisim.state_weight, bisim.reward_weight) == (0.5, 0.5)
    assert float(agent.rl_loss.target_entropy) == pytest.approx(0.2)
    optimizer = agent.optimizer
    assert {g["lr"] for g in optimizer.param_groups} == {3e-4}
    agent.before_update(_batch(agent, cfg), 0)  # no estimate: delta stays 2
    assert agent.theta.delta == 2


def _paper_overrides() -> list[str]:
    """preset=paper on the tiny Pendulum config (the tiny config's sizes, the paper's method)."""
    skip = ("variant", "algo", "collector.", "buffer.")
    overrides = []
    for key, value in _flat(make_config("paper")).items():
        if not key.startswith(skip) and key.startswith(("adm.", "bisim.", "optim.", "zeta_grad")):
            overrides.append(f"{key}={'null' if value is None else value}")
    return overrides


def _flat(cfg, prefix: str = "") -> dict:
    from omegaconf import OmegaConf

    out = {}
    for key, value in OmegaConf.to_container(cfg).items():
        if isinstance(value, dict):
            out.update(_flat(OmegaConf.create(value), f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _batch(agent, cfg):
    from recipe_helpers import replay_batch

    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        data = env.rollout(40, agent.policy(), break_when_any_done=False)
    return replay_batch(cfg, data)


@pytest.mark.parametrize(
    ("override", "changed"),
    [
        ("adm.delta=5", {"theta.delta"}),  # whitening and phi's delta stay as they were
        ("adm.reward_delta=3", {"phi.delta"}),
        ("adm.whiten=false", {"theta.whiten"}),  # the estimate still sets delta
        ("adm.sampler=ddim", {"theta.sampler", "phi.sampler"}),  # documented: both
        ("adm.state_on_path=true", {"theta.on_path"}),
        ("adm.reward_on_path=true", {"phi.on_path"}),
        ("bisim.reward_weight=0.1", {"bisim.reward_weight"}),
        ("optim.max_grad_norm=null", {"optim.max_grad_norm"}),
        ("optim.target_entropy=0.2", {"optim.target_entropy"}),
        ("env.own_obs_noise=0.3", {"theta.known_obs_noise"}),
        ("env.own_reward_noise=0.3", {"phi.known_reward_noise"}),
        ("zeta_grad=bisim", {"zeta.trained_by"}),
    ],
)
def test_an_override_changes_only_the_settings_it_names(override, changed):
    base = resolve(make_config("default", method="cadiff_latent"))
    new = resolve(make_config("default", [override], method="cadiff_latent"))
    assert set(new) == set(base)
    assert {k for k in base if base[k] != new[k]} == changed


def test_delta_and_whitening_are_separate_options(tmp_path):
    """A fixed theta delta with whitening on keeps the estimate for the whitening only."""
    agent, _ = agent_and_batch("cadiff_latent", tmp_path, "adm.delta=5", "adm.whiten=true")
    est, theta = agent.frontend.noise_estimator, agent.theta
    assert est is not None and theta.whitened
    assert theta.delta == 5  # before_update ran: delta kept
    w, _, _ = est.whitening(agent.cfg.adm.whiten_reg)
    torch.testing.assert_close(theta.whiten_map.matrix, w)
    assert not torch.allclose(w, torch.eye(w.shape[0]))
    assert resolve(agent.cfg)["theta.delta"] == 5
    assert resolve(make_config("default", method="cadiff_latent"))["theta.delta"] == ESTIMATED


def test_denoisers_on_the_latent_train_but_stay_off_the_rl_path(tmp_path):
    agent, batch = agent_and_batch("cadiff_latent", tmp_path)
    front = agent.frontend
    assert front.out_key == keys.LATENT and agent.theta is not None and agent.phi is not None
    rl_batch, aux = front(batch)
    rows, td_t, _ = front.causal_states(batch)
    # the actor and the critic read zeta's s_tilde and the observed reward
    torch.testing.assert_close(rl_batch.get(keys.LATENT), td_t.get(keys.LATENT))
    torch.testing.assert_close(rl_batch.get(("next", "reward")), rows.get(("next", "reward")))
    # the critic's graph reaches zeta at t; the TD target's next state is the online zeta's,
    # without a graph (no target encoder, docs/method.md §6)
    assert rl_batch.get(keys.LATENT).requires_grad
    assert not rl_batch.get(("next", keys.LATENT)).requires_grad
    # theta still runs (acting carries its s_hat as guidance) and both denoisers still train
    assert not torch.allclose(td_t.get(keys.STATE_DENOISED), td_t.get(keys.LATENT))
    env = build_env(agent.cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        acted = env.rollout(3, agent.policy())
    assert keys.STATE_DENOISED in acted and keys.PREV_STATE_DENOISED in acted
    assert aux["loss_adm_state"].requires_grad and aux["loss_adm_reward"].requires_grad
    assert aux["loss_bisim_state"] > 0 and aux["loss_bisim_reward"] > 0
    # on the path: the RL batch reads s_hat and r_hat
    agent, batch = agent_and_batch(
        "cadiff_latent", tmp_path, "adm.state_on_path=true", "adm.reward_on_path=true"
    )
    front = agent.frontend
    rl_batch, _ = front(batch)
    rows, td_t, _ = front.causal_states(batch)
    assert front.out_key == keys.STATE_DENOISED
    torch.testing.assert_close(rl_batch.get(keys.STATE_DENOISED), td_t.get(keys.STATE_DENOISED))
    reward = rows.get(("next", "reward"))
    assert not torch.allclose(rl_batch.get(("next", "reward")), reward)


def test_a_run_with_nothing_to_denoise_says_so_at_start(tmp_path):
    quiet = ["env.obs_noise=0", "env.reward_noise=0"]
    with pytest.warns(UserWarning) as record:
        Trainer(tiny(tmp_path / "a", "cadiff_latent", *quiet))
    messages = [str(w.message) for w in record]
    assert any(re.match("theta has nothing to denoise.*identically 0", m) for m in messages)
    assert any(m.startswith("phi has nothing to denoise") for m in messages)
    # the env's own noise, declared: nothing to warn about, and delta sees it
    declared = [*quiet, "env.own_obs_noise=0.2", "env.own_reward_noise=0.2"]
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        Trainer(tiny(tmp_path / "b", "cadiff_latent", *declared))
    assert not [w for w in record if "nothing to denoise" in str(w.message)]
    agent = build_agent(tiny(tmp_path / "c", "cadiff_latent", *declared))
    assert agent.phi.delta == NoiseSchedule().delta_for_std(0.2 / 3.0) > 0
    assert agent.frontend.noise_estimator.obs_noise_std.tolist() == pytest.approx([0.2 / 0.7] * 2)
    agent = build_agent(tiny(tmp_path / "d", "dmbp", *declared))
    assert agent.theta.delta == NoiseSchedule().delta_for_std(0.2 / 0.7) > 0


def test_the_default_cadiff_is_the_gated_kalman_step_before_zeta(tmp_path):
    """``variant=cadiff`` with theta's options null builds what the denoisers' tier ran as
    ``method=theta_obs_kalman_gated`` (its variant's name aside), and the run's saved config
    names the options it ran with."""
    from recipes.settings import resolve_run

    default = resolve_run(make_config("default"))
    tier = resolve_run(make_config("default", method="theta_obs_kalman_gated"))
    assert default.spec == tier.spec
    assert {**default.settings, "variant": "-"} == {**tier.settings, "variant": "-"}
    spec = default.spec
    assert spec.theta_first and spec.theta.kind == "kalman" and spec.theta.guidance == "window"
    assert spec.theta.on_path == "auto" and spec.bisim is None and spec.phi is not None
    trainer = Trainer(tiny(tmp_path, "cadiff"))
    saved = (trainer.exp_dir / "config.yaml").read_text()
    for line in ("state_space: observation", "guidance: window", "state_denoiser: kalman",
                 "state_on_path: auto"):  # fmt: skip
        assert re.search(rf"^  {line}$", saved, flags=re.M), line
    assert trainer.exp_dir.name.startswith("cadiff_tobs_kalman_gated_w4_")


def test_a_config_saved_before_theta_s_options_loads_as_it_ran(tmp_path):
    """A saved config without the four options (tier 1's) reruns theta on the latent with the
    paper-form bisimulation, as it ran, not today's default."""
    from omegaconf import OmegaConf

    from cadiff_torchrl import AgentSpec
    from recipes.checks import validate
    from recipes.config import load_run_config

    saved = OmegaConf.to_container(make_config("default", ["code_commit=dfb0878"]))
    assert isinstance(saved, dict)
    for name in ("state_space", "guidance", "state_denoiser", "state_on_path"):
        del saved["adm"][name]
    OmegaConf.save(OmegaConf.create(saved), tmp_path / "config.yaml")
    loaded = load_run_config(tmp_path / "config.yaml")
    assert validate(loaded) == AgentSpec()
    assert (loaded.adm.state_space, loaded.adm.guidance) == ("latent", "carried")
    assert (loaded.adm.state_denoiser, loaded.adm.state_on_path) == ("diffusion", False)


def test_the_run_records_its_code_commit(tmp_path):
    trainer = Trainer(tiny(tmp_path, "sac"))
    text = (trainer.exp_dir / "config.yaml").read_text()
    (commit,) = re.findall(r"^code_commit: (\S+)$", text, flags=re.M)
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", commit)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["HopperBulletEnv-v0", "Pendulum-v1"])
def test_paper_preset_runs_on_hopper_p_and_pendulum_p(tmp_path, env):
    from recipes.sac_cadiff import main

    summary = main(tiny(tmp_path, "cadiff", f"env.name={env}", preset="paper"))
    assert summary["frames"] == 400
    assert summary["train/delta_state"] == 2 and summary["train/delta_reward"] == 2
    assert "train/grad_zeta/loss_qvalue" not in summary  # Alg. 1: the critic leaves zeta alone
    assert summary["train/loss_bisim_state"] > 0 and summary["train/loss_bisim_reward"] > 0


def test_make_config_names_a_wrong_preset_or_method():
    with pytest.raises(ValueError, match=r"preset: expected one of \[.*'paper'.*\], got 'bogus'"):
        make_config("bogus")
    with pytest.raises(ValueError, match=r"method: expected one of \[.*'sac_encoder'.*\], got 'x'"):
        make_config(method="x")
    assert make_config(method="sac_encoder").variant == "sac_encoder"
