"""Diagnostics that can fail: the samples' nearest-neighbour ratio, the score error at the step
the sampler reads, and the ADM's low-step error over the steps the sampler reads."""

from __future__ import annotations

import pytest
import torch
from recipe_helpers import PENDULUM, build_agent, replay_batch, tiny
from tensordict import TensorDict
from torch import nn

from cadiff_torchrl import ADMLoss, AsyncDiffusionDenoiser, NoiseSchedule, keys
from cadiff_torchrl.metrics.nearest_neighbour import nearest_neighbour_ratio
from recipes.builders import build_env
from recipes.diagnostics import _eps_error_at_read_step


def _on_a_curve(n: int, d: int = 16, seed: int = 0) -> torch.Tensor:
    """``n`` points of a smooth closed curve on the layer-norm sphere (RMS 1 per dim): data
    with a low-dimensional support, as the encoder's latents have."""
    phases = torch.rand(d, generator=torch.Generator().manual_seed(0)) * 6.283  # one curve
    t = torch.rand(n, 1, generator=torch.Generator().manual_seed(seed)) * 6.283
    x = torch.sin(t * torch.arange(1, d + 1).float() + phases)
    return nn.functional.layer_norm(x, (d,))


def test_nearest_neighbour_ratio_is_one_on_the_data_and_large_off_it():
    data = _on_a_curve(512)
    near = nearest_neighbour_ratio(_on_a_curve(512, seed=1), data)  # fresh points of the curve
    far = nearest_neighbour_ratio(nn.functional.layer_norm(torch.randn(512, 16), (16,)), data)
    assert 0.7 < float(near) < 1.5
    assert float(far) > 5.0  # same norm as the data (on its sphere), far from its support
    with pytest.raises(ValueError, match="samples and data"):
        nearest_neighbour_ratio(data[:10], data)


def test_an_untrained_theta_fails_the_sample_diagnostic(tmp_path):
    cfg = tiny(tmp_path, "cadiff_latent")
    agent = build_agent(cfg)  # untrained: its score network predicts eps = 0
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        data = env.rollout(60, agent.policy(), break_when_any_done=False)
        _, aux = agent.frontend(replay_batch(cfg, data))
    assert float(aux["sample_nn_ratio"]) > 3.0


class _ExactAtAllButOneStep(nn.Module):
    """The exact noise predictor for clean data ``x^0 = 0`` (``eps = x^k / sqrt(1 - abar_k)``),
    except at ``wrong_step``, where it predicts 0: an oracle to see which step a diagnostic
    reads."""

    def __init__(self, schedule: NoiseSchedule, x_dim: int, guidance_dim: int, wrong_step: int):
        super().__init__()
        self.x_dim, self.guidance_dim = x_dim, guidance_dim
        self.sigma = schedule.sqrt_one_minus_alphas_cumprod
        self.wrong_step = wrong_step
        self.unused = nn.Linear(1, 1)  # a parameter, so the loss has something to train

    def forward(self, x, k, guidance=None, drop=None):
        k = torch.as_tensor(k).expand(x.shape[:-1])
        eps = x / self.sigma[k].unsqueeze(-1).to(x)
        return torch.where((k == self.wrong_step).unsqueeze(-1), torch.zeros_like(eps), eps)


def _denoiser(sampler: str, delta: int, wrong_step: int, num_steps: int = 500):
    schedule = NoiseSchedule(num_steps=num_steps)
    net = _ExactAtAllButOneStep(schedule, x_dim=4, guidance_dim=5, wrong_step=wrong_step)
    return AsyncDiffusionDenoiser(network=net, schedule=schedule, delta=delta, sampler=sampler)


@pytest.mark.parametrize(("sampler", "read"), [("tweedie", 11), ("ddim", 10), ("ddpm", 10)])
def test_the_score_error_is_read_at_the_step_the_sampler_reads(sampler, read):
    clean = torch.zeros(64, 4)
    td = TensorDict(
        {keys.PREV_STATE_DENOISED: torch.randn(64, 4), keys.PREV_ACTION: torch.randn(64, 1)}, [64]
    )
    assert _denoiser(sampler, delta=10, wrong_step=read).read_step == read
    # wrong exactly where the sampler reads: the diagnostic sees it (1 per dim: predicts 0)
    wrong_there = _eps_error_at_read_step(_denoiser(sampler, 10, wrong_step=read), clean, td)
    assert float(wrong_there) / clean.numel() == pytest.approx(1.0, rel=0.3)
    # wrong one step away: the diagnostic reads an exact prediction
    elsewhere = read + 1 if sampler == "tweedie" else read - 1
    exact = _eps_error_at_read_step(_denoiser(sampler, 10, wrong_step=elsewhere), clean, td)
    assert float(exact) < 1e-8


def test_the_low_step_error_covers_the_step_tweedie_reads():
    """Term A's error on x^0 = 0 data is exact except at delta + 1 (Tweedie's read step): the
    low-step diagnostic must see that step."""
    delta, n = 2, 16384
    den = _denoiser("tweedie", delta=delta, wrong_step=delta + 1, num_steps=50)
    loss = ADMLoss(den, generator=torch.Generator().manual_seed(0))
    td = TensorDict(
        {
            keys.LATENT: torch.zeros(n, 4),
            keys.PREV_STATE_DENOISED: torch.randn(n, 4),
            keys.PREV_ACTION: torch.randn(n, 1),
        },
        [n],
    )
    low = float(loss(td)["adm_low_step_mse"])
    # rows with k <= delta + 1 are 3 of the 50 steps; a third of them are wrong, with error 1
    assert low == pytest.approx(1 / 3, abs=0.06)


@pytest.mark.parametrize(("variant", "name"), [("cadiff_latent", "latent"), ("dmbp", "obs")])
def test_theta_s_information_ratio_is_logged_and_one_for_an_identity_theta(variant, name, tmp_path):
    """Evaluation logs theta's information ratio against the clean copies (on the latent, or
    the raw observation for DMBP). CaDiff's theta before its first update has delta 0 (its
    delta is estimated then): the identity, exactly 1. An untrained DMBP theta has learned
    nothing of the clean signal: not below 0.9."""
    from recipes.diagnostics import denoising_quality

    cfg = tiny(tmp_path, variant)
    agent = build_agent(cfg)
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        episode = env.rollout(80, agent.policy(), break_when_any_done=True)
    quality = denoising_quality(agent, [episode], reward_scale=PENDULUM.reward_scale)
    ratio = quality[f"{name}_information_ratio"]
    if variant == "cadiff_latent":
        assert agent.theta.delta == 0
        assert ratio == pytest.approx(1.0, abs=1e-6)
    else:
        assert ratio > 0.9


@pytest.mark.parametrize("variant", ["sac_encoder", "cadiff", "sac"])
def test_zeta_s_latent_is_probed_for_the_clean_observation(variant, tmp_path):
    """With an encoder, evaluation logs how much of the clean observation zeta's latent
    carries against the noisy observation (the actor's and critic's input); without one,
    nothing. Even untrained, a GRU over the history carries clean signal that one noisy step
    does not (0.26-0.60 over seeds 0-3 here); a latent of the noisy step alone scores 1, the
    clean observation 0."""
    from recipes.diagnostics import denoising_quality

    cfg = tiny(tmp_path, variant)
    agent = build_agent(cfg)
    env = build_env(cfg, PENDULUM, agent.env_transforms(), seed=0)
    with torch.no_grad():
        episodes = [env.rollout(200, agent.policy(), break_when_any_done=True) for _ in range(2)]
    quality = denoising_quality(agent, episodes, reward_scale=PENDULUM.reward_scale)
    if variant == "sac":
        assert "latent_obs_information_ratio" not in quality
    else:
        assert 0.0 < quality["latent_obs_information_ratio"] < 0.8
