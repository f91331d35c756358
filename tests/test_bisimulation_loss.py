"""CaDiff bisimulation losses (docs/method.md §3): paper and pairwise forms, their samples."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    BisimulationLoss,
    NoiseSchedule,
    PairwiseBisimulationLoss,
    ResidualMLPScoreNet,
    conditional_samples,
    keys,
)
from cadiff_torchrl.metrics.tabular import bisimulation_metric
from cadiff_torchrl.objectives.bisimulation import check_bisimulation_weights

B, M, D = 16, 3, 4


def _paper_batch(seed: int = 0, requires_grad: bool = True) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "target_state": torch.randn(B, M, D, generator=g),
            "predicted_state": torch.randn(B, M, D, generator=g).requires_grad_(requires_grad),
            "target_reward": torch.randn(B, M, 1, generator=g),
            "predicted_reward": torch.randn(B, M, 1, generator=g).requires_grad_(requires_grad),
        },
        [B],
    )


# ------------------------------------------------------------------ paper form
@pytest.mark.parametrize("weights", [{}, {"state_weight": 0.2, "reward_weight": 3.0}])
def test_paper_loss_is_its_weight_times_w2_of_the_sample_moments(weights):
    """Eq. (12): L_BS = L_BR = 1/2 E[W2] by default (not Theorem 1's C_s/2, C_r/2)."""
    td = _paper_batch()
    out = BisimulationLoss(**weights)(td)
    for name in ("state", "reward"):
        weight = weights.get(f"{name}_weight", 0.5)
        t, p = td[f"target_{name}"], td[f"predicted_{name}"].detach()
        # by hand: |m1 - m2|^2 + |s1 - s2|^2 with unbiased per-dim stds over the M samples
        w2 = ((t.mean(1) - p.mean(1)).pow(2) + (t.std(1) - p.std(1)).pow(2)).sum(-1).sqrt()
        torch.testing.assert_close(out[f"w2_{name}"], w2.mean())
        torch.testing.assert_close(out[f"loss_bisim_{name}"], weight * w2.mean())


@pytest.mark.parametrize(
    "bad", [{"state_weight": 0.0}, {"reward_weight": -1.0}, {"state_weight": True}]
)
def test_paper_loss_rejects_weights_that_are_not_positive(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        BisimulationLoss(**bad)


def test_paper_loss_std_term_counts():
    """Equal means, different spreads: W2 is exactly the std difference (not zero)."""
    base = torch.randn(B, M, D, generator=torch.Generator().manual_seed(3))
    centred = base - base.mean(1, keepdim=True)
    td = TensorDict({"target_state": centred, "predicted_state": 3.0 * centred}, [B])
    out = BisimulationLoss(reward=False)(td)
    expected = (2.0 * centred.std(1)).pow(2).sum(-1).sqrt().mean()
    torch.testing.assert_close(out["w2_state"], expected)
    assert float(expected) > 0.5


def test_paper_loss_gradient_reaches_only_the_predictions_and_input_is_unchanged():
    td = _paper_batch()
    td["target_state"].requires_grad_(True)
    before = td.clone()
    out = BisimulationLoss()(td)
    (out["loss_bisim_state"] + out["loss_bisim_reward"]).backward()
    assert td["target_state"].grad is None
    assert td["predicted_state"].grad.abs().sum() > 0
    assert td["predicted_reward"].grad.abs().sum() > 0
    assert (td.detach() == before.detach()).all()


def test_paper_loss_is_zero_for_identical_samples_and_set_keys_renames():
    loss = BisimulationLoss(reward=False)
    loss.set_keys(target_state="a", predicted_state="b")
    x = torch.randn(B, M, D)
    out = loss(TensorDict({"a": x, "b": x.clone()}, [B]))
    assert float(out["loss_bisim_state"]) == 0.0
    assert "loss_bisim_reward" not in out.keys()  # noqa: SIM118


@pytest.mark.parametrize(
    ("entries", "error", "match"),
    [
        ({"predicted_state": torch.randn(B, M, D)}, KeyError, "target_state"),
        (
            {"target_state": torch.randn(B, M, D), "predicted_state": torch.randn(B, 2, D)},
            ValueError,
            "same shape",
        ),
        (
            {
                "target_state": torch.full((B, M, D), math.nan),
                "predicted_state": torch.ones(B, M, D),
            },
            ValueError,
            "target_state",
        ),
        (
            {"target_state": torch.randn(B, D), "predicted_state": torch.randn(B, D)},
            ValueError,
            "M",
        ),
    ],
)
def test_paper_loss_bad_inputs_raise(entries, error, match):
    with pytest.raises(error, match=match):
        BisimulationLoss(reward=False)(TensorDict(entries, [B]))


# ------------------------------------------------------------------ weights
def test_weights_outside_theorem_1_warn_and_invalid_weights_raise():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_bisimulation_weights(0.005, 0.99, gamma=0.99)
    with pytest.warns(UserWarning, match="Theorem 1.*c_s = 0.495 < gamma = 0.99"):
        assert not check_bisimulation_weights(0.5, 0.495, gamma=0.99)
    with pytest.warns(UserWarning, match=r"c_r \+ c_s = 1.2 >= 1"):
        check_bisimulation_weights(0.6, 0.6)
    for bad in (0.0, 1.0, -0.1, True):
        with pytest.raises(ValueError, match="c_r"):
            check_bisimulation_weights(bad, 0.5)


# ------------------------------------------------------------------ pairwise form
def test_pairwise_loss_matches_a_hand_computation():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(B, D, generator=g, requires_grad=True)
    reward, nxt = torch.randn(B, 1, generator=g), torch.randn(B, M, D, generator=g)
    loss = PairwiseBisimulationLoss(c_r=0.3, c_s=0.6, generator=torch.Generator().manual_seed(7))
    out = loss(TensorDict({keys.LATENT: z, keys.REWARD_DENOISED: reward, "next_state": nxt}, [B]))
    perm = torch.randperm(B, generator=torch.Generator().manual_seed(7))
    rms = lambda x: x.pow(2).sum(-1).sqrt() / math.sqrt(D)  # noqa: E731
    w2 = (nxt.mean(1) - nxt[perm].mean(1)).pow(2) + (nxt.std(1) - nxt[perm].std(1)).pow(2)
    target = 0.3 * (reward - reward[perm]).abs().squeeze(-1) + 0.6 * rms(w2.sqrt())
    expected = (rms(z - z[perm]) - target).pow(2).mean()
    torch.testing.assert_close(out["loss_bisim_pairwise"], expected)
    out["loss_bisim_pairwise"].backward()
    assert z.grad.abs().sum() > 0


def test_pairwise_target_is_detached():
    z = torch.randn(B, D, requires_grad=True)
    reward = torch.randn(B, 1, requires_grad=True)
    nxt = torch.randn(B, M, D, requires_grad=True)
    out = PairwiseBisimulationLoss(c_r=0.3, c_s=0.6)(
        TensorDict({keys.LATENT: z, keys.REWARD_DENOISED: reward, "next_state": nxt}, [B])
    )
    out["loss_bisim_pairwise"].backward()
    assert reward.grad is None and nxt.grad is None and z.grad is not None


def _chain_mdp():
    """A deterministic 5-state chain, one action; its metric embeds on a line."""
    nxt = [1, 2, 3, 4, 4]
    P = np.zeros((5, 1, 5))
    P[np.arange(5), 0, nxt] = 1.0
    R = np.array([[0.0], [0.2], [0.5], [0.9], [1.0]])
    return P, R, torch.tensor(nxt)


def test_pairwise_fixed_point_is_the_exact_bisimulation_metric():
    """Learning a free embedding table with a soft-updated target reaches paper eq. (11)."""
    c_r, c_s = 0.3, 0.6
    P, R, nxt = _chain_mdp()
    exact = torch.as_tensor(bisimulation_metric(P, R, c_r=c_r, c_s=c_s), dtype=torch.float32)
    torch.manual_seed(0)
    table = torch.nn.Parameter(0.01 * torch.randn(5, D))
    target = table.detach().clone()
    opt = torch.optim.Adam([table], lr=0.01)
    loss = PairwiseBisimulationLoss(c_r=c_r, c_s=c_s, generator=torch.Generator().manual_seed(0))
    states = torch.arange(5).repeat(40)
    reward = torch.as_tensor(R, dtype=torch.float32)[states]
    for _ in range(1500):
        td = TensorDict(
            {
                keys.LATENT: table[states],
                keys.REWARD_DENOISED: reward,
                "next_state": target[nxt[states]].unsqueeze(1),  # deterministic: a point mass
            },
            [states.numel()],
        )
        opt.zero_grad()
        loss(td)["loss_bisim_pairwise"].backward()
        opt.step()
        target.lerp_(table.detach(), 0.05)
    learned = torch.cdist(table.detach(), table.detach()) / math.sqrt(D)
    assert float((learned - exact).abs().max()) < 0.02 * float(exact.max()) + 5e-3, (
        learned,
        exact,
    )


def test_pairwise_loss_is_not_minimised_by_a_constant_encoder():
    z = torch.zeros(B, D, requires_grad=True)
    reward = torch.linspace(-1, 1, B).unsqueeze(-1)
    nxt = torch.zeros(B, 1, D)
    out = PairwiseBisimulationLoss(c_r=0.3, c_s=0.6)(
        TensorDict({keys.LATENT: z, keys.REWARD_DENOISED: reward, "next_state": nxt}, [B])
    )
    assert float(out["loss_bisim_pairwise"].detach()) > 0.01


# ------------------------------------------------------------------ conditional samples
@pytest.fixture(scope="module")
def conditional_gaussian():
    return _trained_conditional_gaussian()


def _trained_conditional_gaussian(steps: int = 1500):
    """theta fitted (delta 0, a pure generator) to x | y ~ N(2 y, 0.3^2) per dim."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    net = ResidualMLPScoreNet(x_dim=2, guidance_dim=2, hidden_dim=64)
    den = AsyncDiffusionDenoiser(
        network=net,
        schedule=NoiseSchedule(num_steps=500),
        in_key="x",
        guidance_keys=("y", "a"),
        delta=0,
    )
    adm = ADMLoss(den, guidance_dropout=0.1, generator=gen)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    for _ in range(steps):
        y = torch.rand(256, 1, generator=gen) * 2 - 1
        x = 2 * y + 0.3 * torch.randn(256, 2, generator=gen)
        loss = adm(TensorDict({"x": x, "y": y, "a": torch.zeros(256, 1)}, [256]))["loss_adm"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.zero_grad(set_to_none=True)
    return den


def _data_range(x0: torch.Tensor) -> torch.Tensor:
    return x0.clamp(-3.0, 3.0)  # the data lie in [-2.9, 2.9]


@pytest.mark.slow  # learning: 1,500 training steps (about 50 s on one core)
@pytest.mark.parametrize("y", [-0.5, 0.5])
def test_conditional_samples_match_a_known_conditional_gaussian(conditional_gaussian, y: float):
    noise = torch.randn(1, 4000, 2, generator=torch.Generator().manual_seed(1))
    state, action = torch.full((1, 1), y), torch.zeros(1, 1)
    with torch.no_grad():
        samples = conditional_samples(
            conditional_gaussian, state, action, noise, num_steps=10, project=_data_range
        )[0]
    # measured: mean 2y - (0.01..0.12), std 0.23-0.26 (target 0.3); without the x^0
    # projection the std is 2.3-2.6 (an eps error at k = K is divided by sqrt(abar_K))
    assert samples.mean(0).sub(2 * y).abs().max() < 0.15
    assert samples.std(0).sub(0.3).abs().max() < 0.1


def test_conditional_samples_differentiate_the_guidance_not_the_weights():
    den = _trained_conditional_gaussian(steps=20)  # any weights that read the guidance
    state = torch.zeros(8, 1, requires_grad=True)
    samples = conditional_samples(den, state, torch.zeros(8, 1), torch.randn(8, 2, 2), num_steps=3)
    samples.sum().backward()
    assert state.grad is not None and state.grad.abs().sum() > 0
    assert all(p.grad is None for p in den.network.parameters())
    assert all(p.requires_grad for p in den.network.parameters())  # flags restored
