"""recipes/sac_cadiff.py: config checks, gradient flow of the composed agent, end-to-end runs."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from recipe_helpers import PENDULUM, VARIANTS, agent_and_batch, build_agent, tiny

from cadiff_torchrl import keys
from recipes.builders import build_env
from recipes.checks import ConfigError
from recipes.sac_cadiff import Trainer, main, make_config
from recipes.variants import parts_of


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
        ("bisim.c_r=1.5 bisim.form=pairwise adm.state_space=latent", "bisim.c_r/c_s"),
        ("bisim.form=pairwise", "adm.state_space"),  # the default's theta has no latent
        ("network.encoder=window", "adm.state_space"),  # its theta needs the recurrent zeta
        ("bisim.state_weight=0", "bisim.state_weight"),
        ("bisim.reward_weight=-1", "bisim.reward_weight"),
        ("optim.max_grad_norm=0", "optim.max_grad_norm"),
        ("env.own_obs_noise=-0.1", "env.own_obs_noise"),
        ("env.own_reward_noise=-0.1", "env.own_reward_noise"),
        ("bisim.form=foo", "bisim.form"),
        ("zeta_grad=encoder", "zeta_grad"),
        ("adm.whiten_reg=0", "adm.whiten_reg"),
        ("adm.sampler=euler", "adm.sampler"),
        ("adm.term_a_weight=-1", "adm.term_a_weight"),
        ("checkpoint.every_frames=150", "checkpoint.every_frames"),
        ("checkpoint.every_frames=300", "checkpoint.every_frames"),  # off the 200-frame segments
        ("adm.reward_on_path=maybe", "adm.reward_on_path"),
        ("collector.reseed_every_frames=0", "checkpoint.every_frames"),  # one segment
        ("collector.reseed_every_frames=150", "collector.reseed_every_frames"),
        ("stop_after_frames=300", "stop_after_frames"),
        ("env.norm_frames=1", "env.norm_frames"),
        ("optim.gamma=1.0", "optim.gamma"),
        ("adm.sampling_steps=0", "adm.sampling_steps"),
        ("device=cuda", "device"),
        ("adm.reward_delta=-3", "adm.reward_delta"),
        ("optim.lr=-1", "optim.lr"),
        ("optim.adam_beta1=1.0", "optim.adam_beta1"),
        ("network.critic_hidden=0", "network.critic_hidden"),
        ("optim.policy_delay=0", "optim.policy_delay"),
        ("network.actor_batch_renorm=true", "network.actor_batch_renorm"),  # algo=sac
    ],
)
def test_bad_config_fails_before_training_naming_the_field(tmp_path, override, field):
    cfg = tiny(tmp_path, "cadiff", *override.split())
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        main(cfg)
    assert not any(tmp_path.iterdir())  # nothing was built or written


def test_zeta_grad_bisim_needs_a_bisimulation_loss(tmp_path):
    for variant in ("sac", "sac_encoder", "no_bisim"):
        with pytest.raises(ConfigError, match="zeta_grad"):
            main(tiny(tmp_path, variant, "zeta_grad=bisim"))


def test_weights_outside_theorem_1_warn_but_run(tmp_path):
    from recipes.checks import validate

    with pytest.warns(UserWarning, match="Theorem 1"):
        validate(
            tiny(
                tmp_path,
                "cadiff_latent",
                "bisim.form=pairwise",
                "bisim.c_r=0.5",
                "bisim.c_s=0.495",
            )
        )


@pytest.mark.parametrize("variant", VARIANTS)
def test_policy_and_losses_never_read_clean_keys(variant, tmp_path):
    agent, _ = agent_and_batch(variant, tmp_path)
    modules = [agent.policy(), agent.rl_loss]
    front = agent.frontend
    aux = (front.adm_state_loss, front.adm_reward_loss, front.bisim_loss)
    modules += [m for m in aux if m is not None]
    for module in modules:
        assert not [k for k in module.in_keys if keys.is_clean_key(k)], module


def test_losses_leave_the_batch_unchanged(tmp_path):
    agent, batch = agent_and_batch("cadiff", tmp_path)
    before = batch.clone()
    agent.loss(batch)
    assert (batch == before).all()
    assert set(batch.keys(True, True)) == set(before.keys(True, True))


#: every variant on SAC, then the plain and the CaDiff agent on TD3 and CrossQ
TRAIN_CASES = [(v, "sac") for v in (*VARIANTS, "cadiff_latent")] + [
    (v, algo) for algo in ("td3", "crossq") for v in ("sac", "cadiff")
]


@pytest.mark.slow
@pytest.mark.parametrize(("variant", "algo"), TRAIN_CASES)
@pytest.mark.parametrize("preset", ["pendulum", "default"])
def test_every_variant_trains_logs_and_evaluates(tmp_path, variant, algo, preset):
    cfg = tiny(tmp_path, variant, f"algo={algo}", preset=preset)
    parts = parts_of(cfg)  # the variant's parts, theta's options as the run resolves them
    summary = main(cfg)
    assert summary["frames"] == 400
    # exactly the losses the variant is made of, each finite (TD3 has no temperature)
    expected = {"loss_qvalue", "loss_actor", *parts.bisim_terms}
    expected |= {"loss_alpha"} if algo != "td3" else set()
    expected |= {"loss_adm_state"} if parts.theta is not None else set()
    expected |= {"loss_adm_reward"} if parts.phi is not None else set()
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
@pytest.mark.parametrize("variant", ["sac", "cadiff", "cadiff_latent"])
def test_same_seed_twice_gives_identical_losses(tmp_path, variant):
    a = main(tiny(tmp_path / "a", variant))
    b = main(tiny(tmp_path / "b", variant))
    assert {k: v for k, v in a.items() if k != "fps"} == {k: v for k, v in b.items() if k != "fps"}


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["sac", "cadiff", "cadiff_latent"])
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
    with pytest.raises(ValueError, match="algo: checkpoint 'sac' vs run 'td3'"):
        Trainer(tiny(tmp_path, "sac", "algo=td3", f"resume={ckpt}"))
    state = torch.load(ckpt, weights_only=True)
    del state["env_stats"]  # what a checkpoint of the previous agent layout lacks
    old = tmp_path / "old.pt"
    torch.save(state, old)
    with pytest.raises(ValueError, match="older version of the recipe"):
        Trainer(tiny(tmp_path, "sac", f"resume={old}"))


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
    agent = build_agent(cfg)
    # raw observations are divided by obs_scale=0.7: the noise std is 0.5 / 0.7 there
    assert agent.theta.delta == NoiseSchedule().delta_for_std(0.5 / 0.7)
    assert agent.theta.delta != NoiseSchedule().delta_for_std(0.5)


@pytest.mark.parametrize("variant", ["sac", "cadiff"])
def test_an_update_moves_the_target_critic_by_tau_toward_the_critic(tmp_path, variant):
    trainer = Trainer(tiny(tmp_path, variant))
    _, batch = agent_and_batch(variant, tmp_path)
    trainer.buffer.extend(batch)
    loss, tau = trainer.agent.rl_loss, trainer.cfg.optim.tau
    before = loss.target_qvalue_network_params.clone()
    trainer.update()
    expected = before.apply(lambda t, o: (1 - tau) * t + tau * o, loss.qvalue_network_params)
    for key, value in loss.target_qvalue_network_params.items(True, True):
        torch.testing.assert_close(value, expected[key])
    assert not (loss.target_qvalue_network_params == before).all()


def test_training_stops_on_a_non_finite_loss_or_batch(tmp_path):
    trainer = Trainer(tiny(tmp_path, "sac"))
    _, batch = agent_and_batch("sac", tmp_path)
    trainer.buffer.extend(batch)
    critic = trainer.agent.rl_loss.qvalue_network_params
    first = next(iter(critic.values(True, True)))
    with torch.no_grad():
        first.fill_(float("nan"))  # a diverged critic: every input finite, the losses are not
    with pytest.raises(FloatingPointError, match=r"loss_\w+ is nan at frame 0: stopping"):
        trainer.update()
    # a non-finite replay batch is refused before any loss, naming it
    trainer = Trainer(tiny(tmp_path, "sac"))
    batch.set(("next", "reward"), torch.full_like(batch.get(("next", "reward")), float("nan")))
    trainer.buffer.extend(batch)
    with pytest.raises(ValueError, match="replay batch contains NaN"):
        trainer.update()


def test_before_update_sets_theta_delta_and_whitening_from_the_latent_noise(tmp_path):
    agent, _ = agent_and_batch("cadiff_latent", tmp_path)
    est, theta = agent.frontend.noise_estimator, agent.theta
    assert est is not None and theta.whitened and est.noise_std > 0
    w, w_inv, std_u = est.whitening(agent.cfg.adm.whiten_reg)
    assert theta.delta == theta.schedule.delta_for_std(std_u) > 0
    torch.testing.assert_close(theta.whiten_map.matrix, w)
    torch.testing.assert_close(theta.unwhiten_map.matrix, w_inv)
    assert not torch.allclose(w, torch.eye(w.shape[0]))  # the latent noise is anisotropic
    # the acting policy and the update share that theta (one module, one buffer)
    policy = list(agent.policy().module)
    assert policy[1] is theta and agent.frontend.adm_state_loss.denoiser is theta


def test_evaluation_diagnostics_measure_denoising_against_the_clean_copies(tmp_path):
    from recipes.diagnostics import denoising_quality

    agent, _ = agent_and_batch("cadiff_latent", tmp_path)
    cfg = agent.cfg
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=1)
    with torch.no_grad():
        episode = env.rollout(30, agent.policy(), break_when_any_done=True)
    quality = denoising_quality(agent, [episode], reward_scale=3.0)
    assert quality["latent_noise_true"] > 0 and quality["eps_mse_at_read_step"] > 0
    assert quality["latent_mse_ratio"] != pytest.approx(1.0)  # theta changes the latent
    # the same theta with the 2-step DDIM chain: another estimate, on the same episodes
    # (not rounding: here they differ by 0.013 and 0.13; the same sampler twice by 1e-5)
    assert abs(quality["latent_mse_ratio_ddim"] - quality["latent_mse_ratio"]) > 2e-3
    assert abs(quality["reward_mse_ratio_ddim"] - quality["reward_mse_ratio"]) > 2e-3
    # an update's latent (16 steps of context from a zero state) is near acting's, not equal
    assert 0 < quality["encoder_burn_in_gap"] < 0.5
    agent.theta.set_delta(0)  # the identity: exactly the perturbed latent's error
    with torch.no_grad():
        episode = env.rollout(30, agent.policy(), break_when_any_done=True)
    quality = denoising_quality(agent, [episode], reward_scale=3.0)
    assert quality["latent_mse_ratio"] == pytest.approx(1.0)
    assert quality["latent_mse_ratio_ddim"] == pytest.approx(1.0)


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra", [["zeta_grad=bisim", "bisim.form=pairwise"], ["zeta_grad=bisim"], ["zeta_grad=critic"]]
)
def test_zeta_grad_settings_train_end_to_end(tmp_path, extra):
    summary = main(tiny(tmp_path, "cadiff_latent", *extra))  # the bisimulation's variant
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
    from recipes.runs import _read_scalar

    extra = ["zeta_grad=bisim", "bisim.form=pairwise", "collector.total_frames=1600"]
    summary = main(tiny(tmp_path, "cadiff_latent", *extra, "checkpoint.every_frames=400"))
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


@pytest.mark.slow
def test_cadiff_itself_learns_pendulum_p_well_above_random(tmp_path):
    """The default CaDiff (the gated Kalman step before zeta) on ``preset=pendulum`` (15k
    frames, seed 0) learns: passed in 709 s on 2 cores. A random policy scores about -1,200;
    the committed CaDiff on the latent (benchmarks/results/paper_and_ours/default, seed 0)
    reads -580, -466, -313 at 9k, 12k, 15k frames."""
    from recipes.runs import _read_scalar

    overrides = [f"logger.log_dir={tmp_path}", "logger.progress_bar=false"]
    main(make_config("pendulum", ["variant=cadiff", *overrides]))
    curve = _read_scalar(next(tmp_path.rglob("eval/return_clean.csv")))
    last_three = [v for _, v in curve[-3:]]
    assert curve[-1][0] == 15_000
    assert sum(last_three) / 3 > -800, curve
    assert curve[-1][1] > -700, curve


def test_config_literals_name_every_variant_and_validate_choices(tmp_path):
    """The ``Literal`` types are the one list of choices: the variants are VARIANTS'
    keys, and a value outside a Literal is refused naming the field."""
    from typing import get_args

    from cadiff_torchrl.spec import ZETA_GRAD
    from recipes.algos import ALGOS
    from recipes.config import Variant, choices

    assert set(get_args(Variant)) == set(VARIANTS)
    assert choices()["algo"] == ALGOS == ("sac", "td3", "crossq")
    assert choices()["zeta_grad"] == ZETA_GRAD
    assert choices()["env.pomdp"] == ("P", "V", "auto", None)
    with pytest.raises(ConfigError, match=r"algo: expected one of \('sac', 'td3', 'crossq'\)"):
        main(tiny(tmp_path, "cadiff", "algo=ppo"))


def test_crossq_batch_renorm_actor_acts_on_its_running_statistics(tmp_path):
    """network.actor_batch_renorm: BatchRenorm after each of the actor's hidden layers; the
    loss trains it on batch statistics, acting (an env step: a batch of 1) reads the running
    ones and leaves them and the train mode as they were."""
    cfg = tiny(
        tmp_path,
        "sac_encoder",
        "algo=crossq",
        "network.actor_batch_renorm=true",
        "network.critic_hidden=32",
    )
    trainer = Trainer(cfg)
    actor = trainer.agent.actor
    renorms = [m for m in actor.modules() if type(m).__name__ == "_RowBatchRenorm"]
    assert len(renorms) == 2 and all(m.warmup_steps == 100_000 for m in renorms)
    trainer.run()
    tracked = [int(m.num_batches_tracked) for m in renorms]
    assert min(tracked) > 0  # the loss's train-mode batches updated them
    state = {k: v.clone() for k, v in actor.state_dict().items()}
    env = trainer.eval_env()
    with torch.no_grad():
        env.rollout(5, trainer.agent.policy())
    env.close()
    assert actor.training
    for name, value in actor.state_dict().items():  # acting moved no statistic
        assert torch.equal(value, state[name]), name
    assert [int(m.num_batches_tracked) for m in renorms] == tracked


@pytest.mark.parametrize(("algo", "delay"), [("td3", 2), ("crossq", 3)])
def test_delayed_actor_updates(tmp_path, algo, delay):
    """TD3 steps its actor and targets every 2nd update, CrossQ its actor every 3rd; the
    critic learns at every update."""
    trainer = Trainer(tiny(tmp_path, "sac", f"algo={algo}"))
    with torch.no_grad():
        data = trainer.eval_env().rollout(100, trainer.agent.policy(), break_when_any_done=False)
    trainer.store(data)
    loss = trainer.agent.rl_loss

    def snapshot(params):
        return torch.cat([p.detach().reshape(-1).clone() for p in params.values(True, True)])

    actor, critic = [], []
    for _ in range(delay + 1):
        actor.append(snapshot(loss.actor_network_params))
        critic.append(snapshot(loss.qvalue_network_params))
        trainer.update()
    actor.append(snapshot(loss.actor_network_params))
    critic.append(snapshot(loss.qvalue_network_params))
    moved = [not torch.equal(a, b) for a, b in itertools.pairwise(actor)]
    assert moved == [True] + [False] * (delay - 1) + [True]  # updates 0 and `delay`
    assert all(not torch.equal(a, b) for a, b in itertools.pairwise(critic))
    if algo == "td3":
        target = snapshot(loss.target_qvalue_network_params)
        trainer.update()  # update delay + 1: no actor step, no target update
        assert torch.equal(target, snapshot(loss.target_qvalue_network_params))


def test_td3_noises_are_fractions_of_the_action_half_range(tmp_path):
    """Pendulum's torque spans [-2, 2]: exploration std 0.2, target smoothing 0.4 clipped at
    1.0 (Fujimoto et al.'s 0.1 / 0.2 / 0.5 of the half-range; TorchRL's are absolute)."""
    agent = build_agent(tiny(tmp_path, "sac", "algo=td3"))
    noise = agent.acting_actor[-1]
    assert float(noise.sigma) == pytest.approx(0.2)
    assert agent.rl_loss.policy_noise == pytest.approx(0.4)
    assert agent.rl_loss.noise_clip == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("algo", "width", "lr", "beta1", "delay"),
    [("sac", 32, 3e-4, 0.9, 1), ("td3", 32, 3e-4, 0.9, 2), ("crossq", 1024, 1e-3, 0.5, 3)],
)
def test_auto_settings_per_algo(tmp_path, algo, width, lr, beta1, delay):
    """'auto' gives SAC and TD3 the recipe's settings and CrossQ its paper's (1,024-wide
    critic with BatchRenorm on its input, warm-up 100,000 updates, lr 1e-3, Adam beta1 0.5,
    actor every 3rd update)."""
    trainer = Trainer(tiny(tmp_path, "sac", f"algo={algo}"))  # tiny: network.hidden=32
    qnet = trainer.agent.rl_loss.qvalue_network.module
    first = next(m for m in qnet.modules() if isinstance(m, torch.nn.Linear))
    assert first.out_features == width
    renorms = [m for m in qnet.modules() if type(m).__name__ == "BatchRenorm1d"]
    assert bool(renorms) == (algo == "crossq")
    # the CrossQ recipes' warm-up (TorchRL's and SB3-contrib's), not BatchRenorm1d's 10,000
    assert all(m.warmup_steps == 100_000 for m in renorms)
    group = trainer.optimizer.param_groups[0]
    assert group["lr"] == lr and group["betas"] == (beta1, 0.999)
    assert trainer.policy_delay == delay
