"""SURE (cadiff_torchrl.metrics.sure) on synthetic Gaussian problems with known answers: it
estimates a denoiser's squared error from the noisy data alone, for linear shrinkage (closed
form), a nonlinear soft threshold and an amplifier (against the clean values' MSE on the
same draws), with per-dimension noise; and it can say a denoiser is worse than nothing."""

from __future__ import annotations

import pytest
import torch

from cadiff_torchrl.metrics.sure import sure, sure_ratio


def _data(n: int, sigma: torch.Tensor, seed: int = 0, sparse: bool = False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, sigma.numel(), generator=g)
    if sparse:  # mostly zeros: where a soft threshold wins
        x = x * 3.0 * (torch.rand(x.shape, generator=g) < 0.1)
    y = x + sigma * torch.randn(x.shape, generator=g)
    return x, y


def test_sure_of_linear_shrinkage_is_its_closed_form():
    """x ~ N(0, 1), sigma 0.5: the Wiener factor a = 1 / (1 + sigma^2) has MSE ratio
    1 / (1 + sigma^2) = 0.8; without the divergence term SURE would say 0.8 - 2a = -0.8."""
    sigma = torch.full((8,), 0.5)
    _, y = _data(20_000, sigma)
    a = 1 / (1 + 0.25)
    ratio = sure_ratio(lambda v: a * v, y, sigma, generator=torch.Generator().manual_seed(1))
    assert ratio == pytest.approx(0.8, abs=0.02)


@pytest.mark.parametrize(
    ("name", "denoise", "sparse"),
    [
        ("soft threshold", lambda v: torch.sign(v) * torch.clamp(v.abs() - 0.4, min=0), True),
        ("amplifier", lambda v: 1.5 * v, False),  # worse than its input: the ratio must say so
        ("identity", lambda v: v, False),
    ],
)
def test_sure_matches_the_clean_values_mse_with_per_dimension_noise(name, denoise, sparse):
    sigma = torch.tensor([0.2, 0.5, 1.0, 0.3])
    x, y = _data(50_000, sigma, sparse=sparse)
    risk, noise = sure(denoise, y, sigma, generator=torch.Generator().manual_seed(2))
    oracle = (denoise(y) - x).pow(2).sum()
    assert float(noise) == pytest.approx(50_000 * float(sigma.pow(2).sum()))
    assert float(risk / noise) == pytest.approx(float(oracle / noise), abs=0.03), name
    if name == "amplifier":
        assert float(risk / noise) > 1.2  # a diagnostic that can fail


def test_sure_s_standard_error_is_its_spread_over_independent_draws():
    """The logged ``*_sure_se`` (recipes/diagnostics.sure_ratios, from the steps' SURE terms)
    against the real spread of the ratio over 400 independent batches of 100 steps, for the
    Wiener shrinkage of a 3-dimensional observation; a constant spread (the identity's, 0)
    or one without the root of the number of steps would miss it by 10x."""
    from cadiff_torchrl.metrics.sure import sure_terms
    from recipes.diagnostics import sure_ratios

    sigma, a = torch.tensor([0.5, 1.0, 0.3]), 0.8
    ratios, errors = [], []
    for seed in range(400):
        _, y = _data(100, sigma, seed=seed)
        risk, var = sure_terms(lambda v: a * v, y, sigma)
        per_step = risk.sum(-1)
        sums = {
            "obs_sure": float(risk.sum()),
            "obs_sure_noise": float(var.sum()),
            "obs_sure_sq": float(per_step.pow(2).sum()),
            "obs_sure_steps": float(per_step.numel()),
        }
        out = sure_ratios(sums)
        ratios.append(out["obs_sure_ratio"])
        errors.append(out["obs_sure_se"])
    spread = torch.tensor(ratios).std().item()
    assert torch.tensor(errors).mean().item() == pytest.approx(spread, rel=0.15)
    assert 0.01 < spread < 0.5  # a problem where the error is neither nothing nor everything


def test_sure_refuses_an_unknown_noise_and_a_reshaping_denoiser():
    y = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="noise_std"):
        sure(lambda v: v, y, 0.0)
    with pytest.raises(ValueError, match="denoise"):
        sure(lambda v: v.sum(-1), y, 0.1)


@pytest.mark.parametrize(
    ("variant", "expected"),
    [
        ("cadiff", {"reward", "obs"}),  # the default: the Kalman step on the observation
        ("cadiff_latent", {"reward"}),
        ("dmbp", {"obs"}),
        ("sac", set()),
        ("sac_encoder", set()),
    ],
)
def test_a_run_logs_sure_where_the_noise_model_holds(tmp_path, variant, expected):
    """phi's reward and a raw-observation theta get SURE in training (the newest batch) and
    in evaluation; the latent theta does not (its noise is not a known Gaussian)."""
    from recipe_helpers import tiny

    from recipes.sac_cadiff import main

    summary = main(tiny(tmp_path, variant, "logger.exp_name=run"))
    for where in ("train", "eval"):
        logged = {k.split("/")[1].split("_")[0] for k in summary if k.startswith(f"{where}/")
                  and k.endswith("_sure_ratio")}  # fmt: skip
        assert logged == expected, (where, logged)
    for name in expected:
        for where in ("train", "eval"):
            rows = (tmp_path / "run" / "scalars" / where / f"{name}_sure_ratio.csv").read_text()
            values = [float(line.split(",")[1]) for line in rows.splitlines()]
            assert values and all(0 < v < 10 for v in values), (where, values)


def test_an_env_s_own_noise_withholds_the_clean_copy_ratios(tmp_path):
    """Declared own noise: the clean copies carry it, so the ratios against them are
    withheld (said once at start) and SURE, which reads the declared std, reports."""
    from recipe_helpers import tiny

    from recipes.sac_cadiff import main

    cfg = tiny(tmp_path, "cadiff_latent", "env.own_reward_noise=0.05", "logger.exp_name=run")
    with pytest.warns(UserWarning, match="clean-copy reward diagnostics are withheld"):
        summary = main(cfg)
    assert "eval/reward_mse_ratio" not in summary
    assert "eval/reward_sure_ratio" in summary
    assert "eval/latent_mse_ratio" in summary  # the observations bring none


def test_the_sure_gate_puts_phi_on_the_path_while_its_running_ratio_is_below_one():
    from types import SimpleNamespace

    from recipes.diagnostics import SureGate

    frontend = SimpleNamespace(reward_on_path=False)
    gate = SureGate(momentum=0.5)
    seen = [
        gate.step(frontend, {"reward_sure_ratio": r})["reward_on_path"]
        for r in (1.4, 0.8, 0.4, 0.4)
    ]
    # running ratio 1.4, 1.1, 0.75, 0.575: off, off, on, on
    assert seen == [0.0, 0.0, 1.0, 1.0] and frontend.reward_on_path is True
    assert gate.step(frontend, {}) == {}  # a batch without phi's SURE leaves the gate alone
    restored, path = SureGate(momentum=0.5), SimpleNamespace(reward_on_path=False)
    restored.restore(path, gate.state())
    assert restored.ratio == gate.ratio and path.reward_on_path is True
    restored.restore(path, SureGate().state())  # a checkpoint from before the first ratio
    assert restored.ratio is None and path.reward_on_path is False


def test_reward_on_path_auto_follows_the_logged_running_sure_ratio(tmp_path):
    from recipe_helpers import tiny

    from recipes.sac_cadiff import Trainer

    trainer = Trainer(tiny(tmp_path, "cadiff", "adm.reward_on_path=auto", "logger.exp_name=run"))
    assert trainer.agent.frontend.reward_on_path is False  # off until SURE says phi helps
    trainer.run()
    folder = tmp_path / "run" / "scalars" / "train"

    def rows(name: str) -> list[float]:
        return [float(line.split(",")[1]) for line in (folder / name).read_text().splitlines()]

    on, running = rows("reward_on_path.csv"), rows("reward_sure_running.csv")
    assert on and on == [float(r < 1.0) for r in running]
    assert trainer.agent.frontend.reward_on_path is bool(on[-1])
    plain = Trainer(tiny(tmp_path / "plain", "cadiff"))
    assert plain.sure_gate is None and plain.agent.frontend.reward_on_path is False
