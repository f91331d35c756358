"""DBCBisimulationLoss (docs/method.md §3 DBC baseline)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from cadiff_torchrl import keys
from cadiff_torchrl.metrics.wasserstein import diagonal_gaussian_w2
from cadiff_torchrl.objectives.dbc import DBCBisimulationLoss, GaussianTransitionModel

OBS, LATENT, ACT, B = 5, 3, 2, 32


def _loss(seed: int = 0) -> DBCBisimulationLoss:
    torch.manual_seed(0)
    encoder = TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 16), nn.Tanh(), nn.Linear(16, LATENT)),
        in_keys=[keys.OBSERVATION],
        out_keys=[keys.LATENT],
    )
    transition = GaussianTransitionModel(latent_dim=LATENT, action_dim=ACT, hidden_dim=16)
    return DBCBisimulationLoss(
        encoder,
        transition,
        nn.Linear(LATENT, 1),
        gamma=0.9,
        generator=torch.Generator().manual_seed(seed),
    )


def _batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(B, OBS, generator=g),
            keys.ACTION: torch.randn(B, ACT, generator=g),
            keys.NEXT: {
                keys.OBSERVATION: torch.randn(B, OBS, generator=g),
                keys.REWARD: torch.randn(B, 1, generator=g),
            },
        },
        batch_size=[B],
    )


EXPECTED = {
    "loss_bisim": ("encoder.",),
    "loss_transition": ("encoder.", "transition_model."),
    "loss_reward": ("encoder.", "transition_model.", "reward_model."),
}


@pytest.mark.parametrize("loss_key", sorted(EXPECTED))
def test_each_loss_reaches_exactly_its_documented_parameters(loss_key):
    loss_module = _loss()
    out = loss_module(_batch())
    loss_module.zero_grad(set_to_none=True)
    out[loss_key].backward()
    for name, p in loss_module.named_parameters():
        reached = p.grad is not None and bool(p.grad.abs().sum() > 0)
        assert reached == name.startswith(EXPECTED[loss_key]), (loss_key, name)


def test_input_unchanged_and_outputs_finite():
    loss_module, td = _loss(), _batch()
    before = td.clone()
    out = loss_module(td)
    assert (td == before).all()
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    for key in loss_module.out_keys:
        assert torch.isfinite(out[key]), key


def test_bisim_loss_matches_formula_for_the_drawn_permutation():
    loss_module, td = _loss(seed=3), _batch()
    out = loss_module(td)
    perm = torch.randperm(B, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        z = loss_module.encoder.module(td[keys.OBSERVATION])
        mu, sigma = loss_module.transition_model(z, td[keys.ACTION])
        r = td[keys.NEXT, keys.REWARD]
        target = (r - r[perm]).abs().sum(-1) + 0.9 * diagonal_gaussian_w2(
            mu, sigma, mu[perm], sigma[perm]
        )
        expected = ((z - z[perm]).abs().sum(-1) - target).pow(2).mean()
    torch.testing.assert_close(out["loss_bisim"], expected)


def test_same_generator_seed_reproduces_losses():
    a, b = _loss(seed=1)(_batch()), _loss(seed=1)(_batch())
    c = _loss(seed=2)(_batch())
    for key in EXPECTED:
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["loss_bisim"], c["loss_bisim"])


def test_transition_loss_is_gaussian_nll_of_next_latent():
    loss_module, td = _loss(), _batch()
    out = loss_module(td)
    with torch.no_grad():
        z = loss_module.encoder.module(td[keys.OBSERVATION])
        z_next = loss_module.encoder.module(td[keys.NEXT, keys.OBSERVATION])
        mu, sigma = loss_module.transition_model(z, td[keys.ACTION])
        nll = -torch.distributions.Normal(mu, sigma).log_prob(z_next).mean()
    # log_prob includes the constant 0.5 log(2 pi), which the loss drops.
    torch.testing.assert_close(
        out["loss_transition"], nll - 0.5 * torch.log(torch.tensor(2 * torch.pi))
    )


def test_set_keys_and_bad_inputs():
    loss_module, td = _loss(), _batch()
    loss_module.set_keys(action="act")
    assert "act" in loss_module.in_keys
    out = loss_module(td.rename_key_(keys.ACTION, "act"))
    assert torch.isfinite(out["loss_bisim"])
    with pytest.raises(KeyError, match="act"):
        loss_module(_batch())
    loss_module.set_keys(action=None)
    bad = _batch()
    bad[keys.NEXT, keys.REWARD][3] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        loss_module(bad)
    with pytest.raises(ValueError, match="gamma"):
        DBCBisimulationLoss(loss_module.encoder, nn.Linear(1, 1), nn.Linear(1, 1), gamma=1.0)
    with pytest.raises(ValueError, match="min_sigma"):
        GaussianTransitionModel(latent_dim=2, action_dim=1, min_sigma=1.0, max_sigma=0.5)
    assert not any(keys.is_clean_key(k) for k in loss_module.in_keys)


def test_fresh_encodings_in_the_batch_are_reused_not_recomputed() -> None:
    loss, td = _loss(), _batch()
    calls = []
    loss.encoder.register_forward_hook(lambda *args: calls.append(1))
    with_enc = td.clone()
    with_enc.set(keys.LATENT, loss.encoder(td.select(keys.OBSERVATION))[keys.LATENT])
    with torch.no_grad():
        z_next = loss.encoder(td[keys.NEXT].select(keys.OBSERVATION))[keys.LATENT]
    with_enc.set((keys.NEXT, keys.LATENT), z_next)
    calls.clear()
    loss.generator.manual_seed(0)
    reused = loss(with_enc)
    assert not calls  # neither o_t nor o_{t+1} encoded again
    loss.generator.manual_seed(0)
    fresh = loss(td)
    for name in ("loss_bisim", "loss_transition", "loss_reward"):
        torch.testing.assert_close(reused[name], fresh[name])
    # stored encodings (no graph) are ignored: the encoder runs on o_t and o_{t+1}
    calls.clear()
    loss(with_enc.apply(lambda t: t.detach()))
    assert len(calls) == 2
