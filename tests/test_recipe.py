"""recipes/sac_cadiff.py: config checks, gradient flow of the composed agent, end-to-end runs."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from cadiff_torchrl import keys
from recipes.agent import Agent
from recipes.builders import EnvStats, build_env, storable
from recipes.config import ConfigError
from recipes.sac_cadiff import Trainer, main, make_config
from recipes.variants import VARIANT_SPECS, components, gradient_table

VARIANTS = tuple(VARIANT_SPECS)

PENDULUM = EnvStats(
    obs_loc=(0.0, 0.0),
    obs_scale=(0.7, 0.7),
    reward_scale=3.0,
    action_low=(-2.0,),
    action_high=(2.0,),
)


def tiny(tmp_path: Path, variant: str, *extra: str, preset: str = "pendulum"):
    return make_config(
        preset,
        [
            f"variant={variant}",
            "collector.total_frames=400",
            "collector.init_random_frames=200",
            "collector.frames_per_batch=100",
            "buffer.batch_size=32",
            "eval.every_frames=200",
            "eval.episodes=1",
            "eval.max_steps=30",
            "checkpoint.every_frames=200",
            "env.norm_frames=100",
            "logger.progress_bar=false",
            f"logger.log_dir={tmp_path}",
            "network.hidden=32",
            "adm.hidden=32",
            *extra,
        ],
    )


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("variant=foo", "variant"),
        ("env.name=CartPole-v1", "env.name"),
        ("env.pomdp=X", "env.pomdp"),
        ("collector.total_frames=-5", "collector.total_frames"),
        ("buffer.size=10", "buffer.batch_size"),
        ("adm.delta=501", "adm.delta"),
        ("adm.delta=-1", "adm.delta"),
        ("env.obs_noise=-0.1", "env.obs_noise"),
        ("bisim.c_r=1.5", "bisim.c_r/c_s"),
        ("bisim.form=foo", "bisim.form"),
        ("zeta_grad=encoder", "zeta_grad"),
        ("adm.whiten_reg=0", "adm.whiten_reg"),
        ("adm.sampler=euler", "adm.sampler"),
        ("adm.term_a_weight=-1", "adm.term_a_weight"),
        ("checkpoint.every_frames=150", "checkpoint.every_frames"),
        ("stop_after_frames=300", "stop_after_frames"),
        ("env.norm_frames=1", "env.norm_frames"),
        ("optim.gamma=1.0", "optim.gamma"),
        ("adm.sampling_steps=0", "adm.sampling_steps"),
        ("device=cuda", "device"),
        ("adm.reward_delta=-3", "adm.reward_delta"),
    ],
)
def test_bad_config_fails_before_training_naming_the_field(tmp_path, override, field):
    cfg = tiny(tmp_path, "cadiff", override)
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        main(cfg)
    assert not any(tmp_path.iterdir())  # nothing was built or written


def test_zeta_grad_bisim_needs_a_bisimulation_loss(tmp_path):
    for variant in ("sac", "sac_encoder", "no_bisim"):
        with pytest.raises(ConfigError, match="zeta_grad"):
            main(tiny(tmp_path, variant, "zeta_grad=bisim"))


def test_weights_outside_theorem_1_warn_but_run(tmp_path):
    from recipes.config import validate

    with pytest.warns(UserWarning, match="Theorem 1"):
        validate(tiny(tmp_path, "cadiff", "bisim.c_r=0.5", "bisim.c_s=0.495"))


def _agent_and_batch(variant: str, tmp_path: Path, *extra: str):
    cfg = tiny(tmp_path, variant, *extra)
    agent = Agent(cfg, PENDULUM)
    env = build_env(cfg, PENDULUM, seed=0)
    with torch.no_grad():
        data = env.rollout(40, agent.policy(), break_when_any_done=False)
    batch = storable(data)
    agent.before_update(batch, 0)  # theta's delta from the latent-noise estimate
    _fit_denoisers(agent, batch)
    return agent, batch


def _fit_denoisers(agent, batch, steps: int = 30) -> None:
    """Train theta and phi on their ADM losses for a few steps, on this batch's inputs. An
    untrained score network predicts eps = 0 (zero output layer), which hides every gradient
    path through it, and generates samples far outside the batch's reward range, where the
    bisimulation's reward clip cuts the gradient; a briefly trained one does neither."""
    front = agent.frontend
    losses = [m for m in (front.adm_state_loss, front.adm_reward_loss) if m is not None]
    if not losses:
        return
    with torch.no_grad():
        rl_batch, _ = front(batch)
    guide = {
        keys.PREV_STATE_DENOISED: rl_batch.get(front.out_key),
        keys.PREV_ACTION: batch["action"],
    }
    nxt = batch.get("next")
    x_state = nxt.get(keys.OBSERVATION)  # DMBP: theta on the raw observation
    if front.encoder is not None:
        with torch.no_grad():
            x_state = front.encoder(nxt.select(*front.encoder.in_keys)).get(keys.LATENT)
    inputs = {
        front.adm_state_loss: {"x": x_state},
        front.adm_reward_loss: {"x": nxt.get(keys.REWARD)},
    }
    params = [p for m in losses for p in m.denoiser.network.parameters()]
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(steps):
        total = sum(
            m(TensorDict({m.tensor_keys.x: inputs[m]["x"], **guide}, batch.batch_size))["loss_adm"]
            for m in losses
        )
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
    agent.zero_grad(set_to_none=True)


#: every variant at the defaults, then the other bisimulation form and zeta_grad settings
GRADIENT_CASES = [(v, "paper", "both") for v in VARIANTS] + [
    ("cadiff", "pairwise", "both"),
    ("no_obs_denoise", "pairwise", "both"),
    ("no_reward_denoise", "pairwise", "both"),
    ("cadiff", "paper", "critic"),
    ("cadiff", "paper", "bisim"),
    ("cadiff", "pairwise", "critic"),
    ("cadiff", "pairwise", "bisim"),
    ("dbc", "paper", "bisim"),
]


@pytest.mark.parametrize(("variant", "form", "zeta_grad"), GRADIENT_CASES)
def test_each_loss_reaches_exactly_its_table_parameters(variant, form, zeta_grad, tmp_path):
    agent, batch = _agent_and_batch(
        variant, tmp_path, f"bisim.form={form}", f"zeta_grad={zeta_grad}"
    )
    _check_gradient_table(agent, batch, variant, zeta_grad)


@pytest.mark.parametrize("algo", ["td3", "crossq"])
@pytest.mark.parametrize("variant", ["sac", "sac_encoder", "dbc", "cadiff"])
def test_other_torchrl_losses_keep_the_gradient_table(algo, variant, tmp_path):
    """TD3Loss and CrossQLoss behind the front-end: their own loss entries (TD3 has no
    alpha), each reaching exactly its table groups; the other entries are detached."""
    agent, batch = _agent_and_batch(variant, tmp_path, f"algo={algo}")
    losses = agent.losses(batch)
    rl = {n for n in losses.keys() if n in ("loss_qvalue", "loss_actor", "loss_alpha")}  # noqa: SIM118
    assert rl == ({"loss_qvalue", "loss_actor"} | ({"loss_alpha"} if algo == "crossq" else set()))
    assert ("alpha" in agent.module_groups()) == (algo == "crossq")
    _check_gradient_table(agent, batch, variant, "both")


@pytest.mark.parametrize("form", ["paper", "pairwise"])
def test_tweedie_sampler_with_term_b_alone_keeps_the_gradient_table(form, tmp_path):
    agent, batch = _agent_and_batch(
        "cadiff", tmp_path, f"bisim.form={form}", "adm.sampler=tweedie", "adm.term_a_weight=0"
    )
    assert agent.theta.sampler == agent.phi.sampler == "tweedie"
    assert agent.frontend.adm_state_loss.term_a_weight == 0.0
    assert agent.frontend._end(agent.theta) == agent.theta.delta > 0  # samples stop above delta
    _check_gradient_table(agent, batch, "cadiff", "both")


def _check_gradient_table(agent, batch, variant: str, zeta_grad: str) -> None:
    """Each loss alone, back-propagated the way the update does (``Agent.backward``), puts a
    non-zero gradient on exactly the groups of its table row."""
    table = gradient_table(zeta_grad)
    groups = agent.module_groups()
    losses = agent.losses(batch)
    assert losses.keys(), "no loss computed"
    for name, value in losses.items():
        assert torch.isfinite(value), name
        if not name.startswith("loss_"):
            assert not value.requires_grad, name  # diagnostics are detached
            continue
        agent.zero_grad(set_to_none=True)
        agent.backward(losses, {name: 1.0}, retain_graph=True)
        reached = {
            group
            for group, ps in groups.items()
            if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
        }
        assert reached == table[name] & set(groups), (variant, name, reached)


@pytest.mark.parametrize("variant", VARIANTS)
def test_policy_and_losses_never_read_clean_keys(variant, tmp_path):
    agent, _ = _agent_and_batch(variant, tmp_path)
    modules = [agent.policy(), agent.rl_loss]
    front = agent.frontend
    aux = (front.adm_state_loss, front.adm_reward_loss, front.bisim_loss)
    modules += [m for m in aux if m is not None]
    for module in modules:
        assert not [k for k in module.in_keys if keys.is_clean_key(k)], module


def test_losses_leave_the_batch_unchanged(tmp_path):
    agent, batch = _agent_and_batch("cadiff", tmp_path)
    before = batch.clone()
    agent.losses(batch)
    assert (batch == before).all()
    assert set(batch.keys(True, True)) == set(before.keys(True, True))


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("preset", ["pendulum", "default"])
def test_every_variant_trains_logs_and_evaluates(tmp_path, variant, preset):
    summary = main(tiny(tmp_path, variant, preset=preset))
    assert summary["frames"] == 400
    # exactly the losses the variant is made of, each finite
    parts = components(variant, "paper")
    expected = {"loss_qvalue", "loss_actor", "loss_alpha", *parts.bisim_terms}
    expected |= {"loss_adm_state"} if parts.theta is not None else set()
    expected |= {"loss_adm_reward"} if parts.phi else set()
    losses = {k.removeprefix("train/"): v for k, v in summary.items() if k.startswith("train/loss")}
    assert set(losses) == expected, (variant, sorted(losses))
    assert all(math.isfinite(v) for v in losses.values())
    # the summary's returns are the last logged evaluation, clean and perturbed apart
    for key in ("return_clean", "return_perturbed"):
        (csv,) = tmp_path.rglob(f"eval/{key}.csv")
        last = float(csv.read_text().strip().splitlines()[-1].split(",")[1])
        assert math.isclose(summary[f"eval/{key}"], last, rel_tol=1e-6), key
    assert summary["eval/return_clean"] != summary["eval/return_perturbed"]


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["sac", "cadiff"])
def test_same_seed_twice_gives_identical_losses(tmp_path, variant):
    a = main(tiny(tmp_path / "a", variant))
    b = main(tiny(tmp_path / "b", variant))
    assert {k: v for k, v in a.items() if k != "fps"} == {k: v for k, v in b.items() if k != "fps"}


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["sac", "cadiff"])
def test_resumed_run_matches_uninterrupted_run(tmp_path, variant):
    straight = Trainer(tiny(tmp_path / "a", variant))
    straight.run()
    first = Trainer(tiny(tmp_path / "b", variant, "stop_after_frames=200"))
    first.run()
    assert first.frames == 200
    ckpt = next((tmp_path / "b").rglob("checkpoint.pt"))
    resumed = Trainer(tiny(tmp_path / "b", variant, f"resume={ckpt}"))
    resumed.run()
    assert resumed.frames == straight.frames
    sa, sb = straight.agent.state_dict(), resumed.agent.state_dict()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


def test_checkpoint_from_another_variant_is_refused(tmp_path):
    first = Trainer(tiny(tmp_path, "sac", "stop_after_frames=200"))
    first.run()
    ckpt = next(tmp_path.rglob("checkpoint.pt"))
    with pytest.raises(ValueError, match="variant: checkpoint 'sac' vs run 'dbc'"):
        Trainer(tiny(tmp_path, "dbc", f"resume={ckpt}"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "switch",
    [["collector.num_workers=2"], ["collector.distributed=true", "collector.num_workers=2"]],
)
def test_multi_process_and_distributed_collection_with_two_workers(tmp_path, switch):
    summary = main(tiny(tmp_path, "cadiff", *switch))
    assert summary["frames"] == 400
    assert math.isfinite(summary["eval/return_clean"])


def test_auto_delta_uses_the_noise_std_in_normalised_units(tmp_path):
    from cadiff_torchrl import NoiseSchedule

    cfg = tiny(tmp_path, "dmbp", "adm.delta=auto", "env.obs_noise=0.5")
    agent = Agent(cfg, PENDULUM)
    # raw observations are divided by obs_scale=0.7: the noise std is 0.5 / 0.7 there
    assert agent.theta.delta == NoiseSchedule().delta_for_std(0.5 / 0.7)
    assert agent.theta.delta != NoiseSchedule().delta_for_std(0.5)


def test_training_stops_on_a_non_finite_loss(tmp_path):
    trainer = Trainer(tiny(tmp_path, "sac"))
    _, batch = _agent_and_batch("sac", tmp_path)
    batch.set(("next", "reward"), torch.full_like(batch.get(("next", "reward")), float("nan")))
    trainer.buffer.extend(batch)
    with pytest.raises(FloatingPointError, match="loss_qvalue is nan"):
        trainer.update()


def test_before_update_sets_theta_delta_and_whitening_from_the_latent_noise(tmp_path):
    agent, _ = _agent_and_batch("cadiff", tmp_path)
    est, theta = agent.frontend.noise_estimator, agent.theta
    assert est is not None and theta.whitened and est.noise_std > 0
    w, w_inv, std_u = est.whitening(agent.cfg.adm.whiten_reg)
    assert theta.delta == theta.schedule.delta_for_std(std_u) > 0
    torch.testing.assert_close(theta.whiten_map.matrix, w)
    torch.testing.assert_close(theta.unwhiten_map.matrix, w_inv)
    assert not torch.allclose(w, torch.eye(w.shape[0]))  # the latent noise is anisotropic
    # the acting policy and the update share that theta (one module, one buffer)
    assert agent.frontend.acting[-1] is theta and agent.frontend.adm_state_loss.denoiser is theta


def test_evaluation_diagnostics_measure_denoising_against_the_clean_copies(tmp_path):
    from recipes.diagnostics import denoising_quality

    agent, _ = _agent_and_batch("cadiff", tmp_path)
    cfg = agent.cfg
    env = build_env(cfg, PENDULUM, seed=1)
    with torch.no_grad():
        episode = env.rollout(30, agent.policy(), break_when_any_done=True)
    quality = denoising_quality(agent, [episode], reward_scale=3.0, history=cfg.network.history)
    assert quality["latent_noise_true"] > 0 and quality["eps_mse_at_delta"] > 0
    assert quality["latent_mse_ratio"] != pytest.approx(1.0)  # theta changes the latent
    agent.theta.set_delta(0)  # the identity: exactly the perturbed latent's error
    with torch.no_grad():
        episode = env.rollout(30, agent.policy(), break_when_any_done=True)
    quality = denoising_quality(agent, [episode], reward_scale=3.0, history=cfg.network.history)
    assert quality["latent_mse_ratio"] == pytest.approx(1.0)


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra", [["zeta_grad=bisim", "bisim.form=pairwise"], ["zeta_grad=bisim"], ["zeta_grad=critic"]]
)
def test_zeta_grad_settings_train_end_to_end(tmp_path, extra):
    summary = main(tiny(tmp_path, "cadiff", *extra))
    assert summary["frames"] == 400 and math.isfinite(summary["eval/return_clean"])
    grads = {k: v for k, v in summary.items() if k.startswith("train/grad_zeta/")}
    if "zeta_grad=bisim" in extra:
        assert "train/grad_zeta/loss_qvalue" not in grads and grads  # bisim alone trains zeta
    else:
        assert set(grads) == {"train/grad_zeta/loss_qvalue"}


@pytest.mark.slow
def test_pairwise_form_alone_keeps_the_encoder_spread(tmp_path):
    """zeta_grad=bisim, bisim.form=pairwise: the metric alone trains zeta and it does not
    collapse (docs/method.md §4: a constant zeta would make the paper's terms trivially zero)."""
    from recipes.tables import _read_scalar

    extra = ["zeta_grad=bisim", "bisim.form=pairwise", "collector.total_frames=1600"]
    summary = main(tiny(tmp_path, "cadiff", *extra, "checkpoint.every_frames=400"))
    assert summary["frames"] == 1600
    curve = _read_scalar(next(tmp_path.rglob("train/encoded_std.csv")))
    first, lowest = curve[0][1], min(v for _, v in curve)
    assert lowest >= 0.5 * first, curve


@pytest.mark.slow
def test_recurrent_encoder_learns_pendulum_p_where_plain_sac_does_not(tmp_path):
    """The README's Pendulum-P finding at 9k frames (seed 0, the committed M4 runs):
    sac_encoder -265, sac -985 (random policy about -1,200). Same seed, same result on this
    machine (a slow test above checks determinism), so the margins are generous."""
    returns = {}
    for variant in ("sac_encoder", "sac"):
        overrides = [
            f"variant={variant}",
            f"logger.log_dir={tmp_path / variant}",
            "collector.total_frames=9000",
            "logger.progress_bar=false",
        ]
        returns[variant] = main(make_config("pendulum", overrides))["eval/return_clean"]
    assert returns["sac_encoder"] > -600, returns
    assert returns["sac"] < -800, returns


def test_config_literals_name_every_variant_and_validate_choices(tmp_path):
    """The ``Literal`` types are the one list of choices: the variants are VARIANT_SPECS'
    keys, and a value outside a Literal is refused naming the field."""
    from typing import get_args

    from recipes.config import Variant, choices

    assert set(get_args(Variant)) == set(VARIANTS)
    assert choices()["algo"] == ("sac", "td3", "crossq")
    assert choices()["env.pomdp"] == ("P", "V", None)
    with pytest.raises(ConfigError, match=r"algo: expected one of \('sac', 'td3', 'crossq'\)"):
        main(tiny(tmp_path, "cadiff", "algo=ppo"))
