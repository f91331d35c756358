"""benchmarks/cost_table.py runs end to end and its FLOPs add up (slow: a benchmark run);
the kit's FLOP counter against hand counts (default)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from benchmarks import cost_table


def _qvalue_flops(in_dim: int, hidden: int, rows: int) -> int:
    """FLOPs of SACLoss's two Q nets per update, by hand: per net and row, the forward is
    ``2 (in*h + h*h + h)``; the critic loss runs it with weight and input grads (3x), the
    target once, the actor loss with input grads only (2x): 6 forwards' worth per net."""
    forward = 2 * (in_dim * hidden + hidden * hidden + hidden)
    return 2 * 6 * forward * rows


@pytest.fixture(scope="module")
def result(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("cost") / "table"
    argv = ["cost_table.py", "--preset", "pendulum", "--batch", "32", "--updates", "2"]
    argv += ["--repeats", "1", "--variants", "sac,cadiff,cadiff_latent"]
    argv += ["--out", str(out), "--device", "cpu"]
    saved, sys.argv = sys.argv, argv
    try:
        cost_table.main()
    finally:
        sys.argv = saved
    assert Path(f"{out}_modules.csv").exists() and Path(f"{out}_updates.csv").exists()
    return json.loads(out.with_suffix(".json").read_text())


@pytest.mark.slow
def test_table_has_every_section_and_a_ratio_per_target(result):
    assert set(result["modules"]) == {"zeta", "theta", "phi", "actor", "qvalue"}
    assert set(result["updates"]) == {"sac", "cadiff", "cadiff_latent"}
    for u in result["updates"].values():
        assert u["update_ms"] > 0 and u["act_ms"] > 0 and u["peak_mb"] > 0
    assert result["updates"]["cadiff_latent"]["gflops"] > result["updates"]["sac"]["gflops"]
    # the default's Kalman step (a predictor, no whitening) is counted as theta: more than sac's
    kalman = result["updates"]["cadiff"]
    assert kalman["gflops"] > result["updates"]["sac"]["gflops"]
    # update, acting and replay bytes against sac, the ADM FLOPs
    assert [t["bound"] for t in result["targets"]] == [2.0, 1.5, 1.5, 1.4]
    assert all(u["replay_bytes"] > 0 for u in result["updates"].values())
    assert result["header"]["torch"] and result["header"]["batch"] == 32


@pytest.mark.slow
def test_module_flops_match_hand_counts(result):
    """The Q nets' share (the rest of the update) equals the hand count at both batch sizes;
    the modules' shares of cadiff on the latent add up to no more than its whole update."""
    q = result["modules"]["qvalue"]
    in_dim = 16 + 1  # latent s_hat (16) + Pendulum action (1); hidden 256
    assert q["gflops"] * 1e9 == pytest.approx(_qvalue_flops(in_dim, 256, 32), rel=1e-6)
    assert q["gflops_paper_batch"] * 1e9 == pytest.approx(_qvalue_flops(in_dim, 256, 64), rel=1e-6)
    total = sum(m["gflops"] for m in result["modules"].values())
    assert total == pytest.approx(result["updates"]["cadiff_latent"]["gflops"], rel=1e-6)
    assert all(m["gflops"] > 0 and m["params"] > 0 for m in result["modules"].values())


def test_module_flops_count_forward_and_backward_per_named_module():
    """One linear layer named, one not: forward 2*rows*in*out per layer; backward adds the
    input and weight gradients (2x forward) of each layer that needs them."""
    import torch
    from torch import nn

    from benchmarks import kit

    net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))
    x = torch.ones(3, 4)  # no input grad: the first layer's backward is its weight grad only
    with kit.ModuleFlops({"last": net[2]}) as counter:
        net(x).sum().backward()
    first, last = 2 * 3 * 4 * 8, 2 * 3 * 8 * 2
    assert counter.flops["last"] == 3 * last  # forward, input grad, weight grad
    assert counter.total == 2 * first + 3 * last
    assert kit.count_flops(lambda: net(x)) == first + last


def test_recipe_trainer_builds_any_method_and_names_a_wrong_one(tmp_path):
    """``paper`` (a ``+method=`` name, not a variant) gets the paper's method fields; an
    unknown name is refused naming the parameter."""
    from benchmarks import kit
    from recipes.runs import _is_paper_method

    with pytest.raises(ValueError, match=r"variant: expected one of .*'paper'.*got 'bogus'"):
        kit.recipe_trainer("bogus", log_dir=str(tmp_path))
    trainer = kit.recipe_trainer("paper@td3", log_dir=str(tmp_path), preset="pendulum", batch=32)
    cfg = trainer.cfg
    assert cfg.variant == "cadiff" and cfg.algo == "td3" and cfg.buffer.batch_size == 32
    assert _is_paper_method(cfg)  # every field of paper_method() as the paper preset sets it


def test_every_denoiser_on_the_path_is_counted_as_theta(tmp_path):
    """The FLOP counter names theta's parts whatever theta is: the Kalman step before zeta
    (a predictor, no whitening maps) is counted, and its share is part of the update's."""
    from benchmarks import kit

    trainer = kit.recipe_trainer(
        "theta_obs_kalman_gated", log_dir=str(tmp_path), preset="pendulum", batch=16
    )
    total, per = cost_table.update_flops(trainer, 16)
    assert per["theta"] > 0 and per["theta"] < total
