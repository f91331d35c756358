"""BisimulationLoss with stand-in encoder and denoisers (SPEC §3, §4)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from cadiff_torchrl import keys
from cadiff_torchrl.objectives.bisimulation import BisimulationLoss

OBS, LATENT, ACT, B = 5, 3, 2, 16


class _GuidedMLP(nn.Module):
    """Stand-in denoiser network: ``x + noise_scale * eps + MLP(x, s, a)``."""

    def __init__(self, x_dim: int, noise_scale: float = 0.0, seed: int = 0) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(x_dim + LATENT + ACT, 16), nn.Tanh(), nn.Linear(16, x_dim)
        )
        self.noise_scale = noise_scale
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, x: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        eps = torch.randn(x.shape, generator=self.gen)
        return x + self.noise_scale * eps + self.net(torch.cat([x, s, a], -1))


def _modules(noise_scale: float = 0.0):
    torch.manual_seed(0)
    encoder = TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 16), nn.Tanh(), nn.Linear(16, LATENT)),
        in_keys=[keys.OBSERVATION],
        out_keys=[keys.STATE_NOISY],
    )
    theta = TensorDictModule(
        _GuidedMLP(LATENT, noise_scale, seed=1),
        in_keys=[(keys.NEXT, keys.STATE_NOISY), keys.PREV_STATE, keys.PREV_ACTION],
        out_keys=[keys.STATE],
    )
    phi = TensorDictModule(
        _GuidedMLP(1, noise_scale, seed=2),
        in_keys=[(keys.NEXT, keys.REWARD), keys.PREV_STATE, keys.PREV_ACTION],
        out_keys=[keys.REWARD_DENOISED],
    )
    return encoder, theta, phi


def _batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(B, OBS, generator=g),
            keys.STATE: torch.randn(B, LATENT, generator=g),
            keys.ACTION: torch.randn(B, ACT, generator=g),
            keys.NEXT: {
                keys.STATE_NOISY: torch.randn(B, LATENT, generator=g),
                keys.REWARD: torch.randn(B, 1, generator=g),
            },
        },
        batch_size=[B],
    )


def _loss(num_samples: int = 1, noise_scale: float = 0.0, **kw) -> BisimulationLoss:
    encoder, theta, phi = _modules(noise_scale)
    return BisimulationLoss(encoder, theta, phi, c_r=0.4, c_s=0.5, num_samples=num_samples, **kw)


def _named_grads(loss_module: BisimulationLoss, loss: torch.Tensor) -> dict[str, bool]:
    loss_module.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    return {
        n: p.grad is not None and bool(p.grad.abs().sum() > 0)
        for n, p in loss_module.named_parameters()
    }


def test_input_tensordict_is_unchanged_and_outputs_finite():
    loss_module, td = _loss(num_samples=4, noise_scale=0.1), _batch()
    before = td.clone()
    out = loss_module(td)
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    assert (td == before).all()
    for key in loss_module.out_keys:
        assert torch.isfinite(out[key]).all(), key
    assert out["loss_bisim_state"] > 0 and out["loss_bisim_reward"] > 0


@pytest.mark.parametrize("loss_key", ["loss_bisim_state", "loss_bisim_reward"])
def test_each_bisim_loss_reaches_only_the_encoder(loss_key):
    loss_module = _loss(num_samples=2, noise_scale=0.1)
    grads = _named_grads(loss_module, loss_module(_batch())[loss_key])
    for name, has_grad in grads.items():
        assert has_grad == name.startswith("encoder."), name
    diagnostics = loss_module(_batch())
    for key in ("w2_state", "w2_reward", "bisim_distance", "encoded_std"):
        assert not diagnostics[key].requires_grad


def test_point_mass_loss_equals_half_weighted_euclidean_distance():
    loss_module, td = _loss(num_samples=1), _batch()
    out = loss_module(td)
    theta = loss_module.state_denoiser.module
    with torch.no_grad():
        zeta = loss_module.encoder.module(td[keys.OBSERVATION])
        x, a = td[keys.NEXT, keys.STATE_NOISY], td[keys.ACTION]
        dist = (theta(x, td[keys.STATE], a) - theta(x, zeta, a)).norm(dim=-1)
    torch.testing.assert_close(out["loss_bisim_state"], 0.5 * 0.5 * dist.mean())
    torch.testing.assert_close(out["w2_state"], dist.mean())


def test_multi_sample_summary_includes_std_difference():
    # M = 64 noisy samples per distribution: W2 of the summaries is the mean gap of the
    # deterministic parts plus sampling error of the 64-sample means and stds.
    loss_module, td = _loss(num_samples=64, noise_scale=0.5), _batch()
    out = loss_module(td)
    theta = loss_module.state_denoiser.module
    with torch.no_grad():
        zeta = loss_module.encoder.module(td[keys.OBSERVATION])
        x, a = td[keys.NEXT, keys.STATE_NOISY], td[keys.ACTION]
        mean_gap = (
            theta.net(torch.cat([x, td[keys.STATE], a], -1))
            - theta.net(torch.cat([x, zeta, a], -1))
        ).norm(dim=-1)
    # Tolerance: 5 sigma of the mean/std differences, sigma = 0.5 sqrt(2 d / 64).
    tol = 5 * 0.5 * (2 * LATENT / 64) ** 0.5
    assert out["w2_state"].item() == pytest.approx(float(mean_gap.mean()), abs=tol)


def test_identical_conditioning_gives_zero_loss():
    # If zeta(o_t) equals s_hat_t, target and prediction coincide.
    loss_module, td = _loss(num_samples=1), _batch()
    with torch.no_grad():
        td[keys.STATE] = loss_module.encoder.module(td[keys.OBSERVATION])
    out = loss_module(td)
    assert out["loss_bisim_state"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["loss_bisim_reward"].item() == pytest.approx(0.0, abs=1e-6)
    grads = torch.autograd.grad(out["loss_bisim_state"], list(loss_module.encoder.parameters()))
    assert all(torch.isfinite(g).all() for g in grads)


def test_set_keys_reads_renamed_entries():
    loss_module, td = _loss(), _batch()
    ref = loss_module(td)
    renamed = td.rename_key_(keys.STATE, "s_hat").rename_key_(keys.ACTION, "act")
    loss_module.set_keys(state="s_hat", action="act")
    assert "s_hat" in loss_module.in_keys and keys.STATE not in loss_module.in_keys
    out = loss_module(renamed)
    torch.testing.assert_close(out["loss_bisim_state"], ref["loss_bisim_state"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss_module.set_keys(wrong="x")


def test_same_seed_gives_same_multi_sample_loss():
    outs = [_loss(num_samples=4, noise_scale=0.3)(_batch()) for _ in range(2)]
    assert torch.equal(outs[0]["loss_bisim_state"], outs[1]["loss_bisim_state"])


def test_no_clean_keys_are_read():
    assert not any(keys.is_clean_key(k) for k in _loss().in_keys)
    encoder, theta, phi = _modules()
    encoder.in_keys = [keys.OBSERVATION_CLEAN]
    with pytest.raises(ValueError, match="clean"):
        BisimulationLoss(encoder, theta, phi, c_r=0.4, c_s=0.5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"c_r": 0.0, "c_s": 0.5}, "c_r must be"),
        ({"c_r": 0.4, "c_s": 1.2}, "c_s must be"),
        ({"c_r": 0.5, "c_s": 0.6}, "c_r \\+ c_s"),
        ({"c_r": 0.1, "c_s": 0.5, "gamma": 0.99}, "c_s must be >= gamma"),
        ({"c_r": 0.1, "c_s": 0.5, "num_samples": 0}, "num_samples"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    encoder, theta, phi = _modules()
    with pytest.raises(ValueError, match=match):
        BisimulationLoss(encoder, theta, phi, **kwargs)


def test_bad_inputs_raise():
    loss_module = _loss()
    td = _batch()
    td[keys.NEXT, keys.REWARD][0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        loss_module(td)
    td = _batch()
    td[keys.ACTION] = torch.zeros(B, ACT)
    bad = TensorDict({**td.to_dict(), keys.ACTION: torch.zeros(B, 1, ACT)}, batch_size=[B])
    with pytest.raises(ValueError, match="batch shape"):
        loss_module(bad)
    with pytest.raises(KeyError, match="state_denoised"):
        loss_module(td.exclude(keys.STATE))


def test_real_async_diffusion_denoisers_give_encoder_only_gradients():
    from cadiff_torchrl.diffusion.denoiser import AsyncDiffusionDenoiser
    from cadiff_torchrl.diffusion.networks import ResidualMLPScoreNet
    from cadiff_torchrl.diffusion.schedule import NoiseSchedule

    torch.manual_seed(0)
    schedule = NoiseSchedule(num_steps=50)
    denoisers = []
    for x_key, out_key, dim in (
        ((keys.NEXT, keys.STATE_NOISY), keys.STATE, LATENT),
        ((keys.NEXT, keys.REWARD), keys.REWARD_DENOISED, 1),
    ):
        net = ResidualMLPScoreNet(x_dim=dim, guidance_dim=LATENT + ACT, hidden_dim=16)
        nn.init.normal_(net.out.weight, std=0.3)  # the zero init would hide guidance gradients
        denoisers.append(
            AsyncDiffusionDenoiser(
                network=net,
                schedule=schedule,
                in_key=x_key,
                out_key=out_key,
                delta=3,
                sampler="ddpm",
                num_sampling_steps=3,
                generator=torch.Generator().manual_seed(dim),
            )
        )
    encoder = _modules()[0]
    loss_module = BisimulationLoss(encoder, *denoisers, c_r=0.4, c_s=0.5, num_samples=4)
    td = _batch()
    before = td.clone()
    out = loss_module(td)
    assert (td == before).all()
    for loss_key in ("loss_bisim_state", "loss_bisim_reward"):
        assert torch.isfinite(out[loss_key]) and out[loss_key] > 0
        grads = _named_grads(loss_module, out[loss_key])
        for name, has_grad in grads.items():
            assert has_grad == name.startswith("encoder."), (loss_key, name)


@pytest.mark.slow
def test_encoder_keeps_spread_on_hopper_p_batches():
    """No collapse: 300 updates of zeta with L_BS + L_BR + a one-step critic keep the spread.

    The grounding term is a critic with gamma = 0 (Q(zeta(o_t), a_t) regresses r_{t+1}).
    Measured while writing this test (docs/bisimulation.md): L_BS + L_BR alone (with theta, phi
    learning) and a bootstrapped TD(0.99) critic alone both collapse the mean per-dim std
    0.34 -> ~0.05 in 300 updates on these random-policy batches.
    """
    from cadiff_torchrl.bisim.encoder import encode_transitions, encoder_transforms, make_encoder
    from cadiff_torchrl.diffusion.denoiser import AsyncDiffusionDenoiser
    from cadiff_torchrl.diffusion.networks import ResidualMLPScoreNet
    from cadiff_torchrl.diffusion.schedule import NoiseSchedule
    from cadiff_torchrl.envs.factory import make_env
    from cadiff_torchrl.objectives.adm import ADMLoss

    torch.manual_seed(0)
    env = make_env("HopperBulletEnv-v0", pomdp="P", obs_noise=0.5, reward_noise=0.5, seed=0)
    env = encoder_transforms(env, history=4)
    data = env.rollout(1024, break_when_any_done=False).reshape(-1)  # random actions
    env.close()
    obs_dim, act_dim, latent = 9, 3, 8
    encoder = make_encoder(obs_dim, act_dim, hidden=32, latent_dim=latent)
    schedule = NoiseSchedule(num_steps=500)
    denoisers = [
        AsyncDiffusionDenoiser(
            network=ResidualMLPScoreNet(x_dim=dim, guidance_dim=latent + act_dim, hidden_dim=32),
            schedule=schedule,
            in_key=x_key,
            guidance_keys=(keys.STATE, keys.ACTION),
            out_key=out_key,
            delta=2,
        )
        for x_key, out_key, dim in (
            ((keys.NEXT, keys.STATE_NOISY), "theta_out", latent),
            ((keys.NEXT, keys.REWARD), "phi_out", 1),
        )
    ]
    bisim = BisimulationLoss(encoder, *denoisers, c_r=0.4, c_s=0.5)
    adm = [ADMLoss(d, generator=torch.Generator().manual_seed(i)) for i, d in enumerate(denoisers)]
    critic = nn.Sequential(nn.Linear(latent + act_dim, 64), nn.ReLU(), nn.Linear(64, 1))
    params = [*encoder.parameters(), *critic.parameters()]
    params += [p for d in denoisers for p in d.parameters()]
    opt = torch.optim.Adam(params, lr=3e-4)
    gen = torch.Generator().manual_seed(0)

    def spread() -> torch.Tensor:
        with torch.no_grad():
            return encoder(data.select(keys.HISTORY).copy())[keys.STATE_NOISY].std(0)

    initial = spread()
    for _ in range(300):
        batch = data[torch.randint(0, data.shape[0], (128,), generator=gen)]
        z, z_next = encode_transitions(encoder, batch)
        window = batch[keys.HISTORY]
        prev_action = window[:, -1, obs_dim : obs_dim + act_dim]
        with torch.no_grad():  # s_hat_t: theta on s_tilde_t guided by (s_tilde_t, a_{t-1})
            s_hat = denoisers[0].denoise(z.detach(), torch.cat([z.detach(), prev_action], -1))
        action, reward = batch[keys.ACTION], batch[keys.NEXT, keys.REWARD]
        td = TensorDict(
            {
                keys.HISTORY: window,
                keys.STATE: s_hat,
                keys.ACTION: action,
                keys.NEXT: {keys.STATE_NOISY: z_next.detach(), keys.REWARD: reward},
            },
            batch_size=[128],
        )
        q = critic(torch.cat([z, action], -1))
        loss_critic = (q - reward).pow(2).mean()  # one-step critic: grounding in rewards
        out = bisim(td)
        loss = out["loss_bisim_state"] + out["loss_bisim_reward"] + loss_critic
        loss = loss + sum(a(td)["loss_adm"] for a in adm)
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = spread()
    print(f"per-dim std of s_tilde: initial {initial.tolist()}, final {final.tolist()}")
    # Floor: every latent dim keeps a batch std >= 0.1 (the LayerNorm head has RMS 1 per
    # sample, so a collapsed encoder would give ~0 across the batch).
    assert (final > 0.1).all(), final


def test_precomputed_encoding_is_reused_and_gives_the_same_losses() -> None:
    loss, td = _loss(), _batch()
    fresh = loss(td)
    with_encoding = td.clone()
    encoded = loss.encoder(td.select(keys.OBSERVATION))[keys.STATE_NOISY]
    with_encoding.set(keys.STATE_NOISY, encoded)
    reused = loss(with_encoding)
    for name in ("loss_bisim_state", "loss_bisim_reward"):
        assert torch.allclose(fresh[name], reused[name])
    reused["loss_bisim_state"].backward()
    assert all(p.grad is not None for p in loss.encoder.parameters())
    # an encoding with a graph is the one used; a stored one (no graph) is recomputed
    with_encoding.set(keys.STATE_NOISY, torch.zeros_like(encoded).requires_grad_())
    assert not torch.allclose(loss(with_encoding)["loss_bisim_state"], fresh["loss_bisim_state"])
    with_encoding.set(keys.STATE_NOISY, torch.zeros_like(encoded))
    assert torch.allclose(loss(with_encoding)["loss_bisim_state"], fresh["loss_bisim_state"])


def test_time_batch_gives_the_flat_batch_losses() -> None:
    loss, td = _loss(), _batch()
    flat = loss(td)
    timed = loss(td.reshape(2, -1))  # a [B, T] batch of the same transitions
    for name in ("loss_bisim_state", "loss_bisim_reward"):
        assert torch.allclose(flat[name], timed[name])


def test_target_means_equal_the_denoisers_run_on_s_hat_t() -> None:
    """``target_state`` / ``target_reward`` are what a critic would get by calling theta and
    phi on (s_tilde_{t+1} | s_hat_t, a_t) itself: the recipe reuses them (no second call)."""
    loss, td = _loss(), _batch()
    out = loss(td)
    guided = td.clone()
    guided.set(keys.PREV_STATE, td[keys.STATE])
    guided.set(keys.PREV_ACTION, td[keys.ACTION])
    with torch.no_grad():
        state = loss.state_denoiser(guided.clone())[keys.STATE]
        reward = loss.reward_denoiser(guided.clone())[keys.REWARD_DENOISED]
    torch.testing.assert_close(out["target_state"], state)
    torch.testing.assert_close(out["target_reward"], reward)
    assert not out["target_state"].requires_grad and not out["target_reward"].requires_grad
