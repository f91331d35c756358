"""The linear probe of benchmarks/experiments/bench_latent_probe.py on data with a known
answer: the clean signal scores 0, the noisy input 1, features that know nothing of the
clean signal far above 1 (the probe can fail), two independent noisy views 2/3."""

from __future__ import annotations

import pytest
import torch

from benchmarks.experiments.bench_latent_probe import probe


def test_the_probe_scores_known_features():
    g = torch.Generator().manual_seed(0)
    clean = torch.randn(4000, 5, generator=g)
    noisy = clean + torch.randn(4000, 5, generator=g)  # 1 - R^2 = 0.5 per dimension
    second = clean + torch.randn(4000, 5, generator=g)
    unrelated = torch.randn(4000, 16, generator=g)
    data = {"clean": clean, "noisy": noisy, "latent": unrelated, "theta": clean}
    data["views"] = torch.cat([noisy, second], -1)  # two independent noisy views
    data["latent+noisy"] = torch.cat([unrelated, noisy], -1)
    got = probe(data)
    assert got["noisy_ratio"] == 1.0 and got["noisy"] == pytest.approx(0.5, abs=0.03)
    assert got["theta_ratio"] == pytest.approx(0.0, abs=1e-9)
    assert got["latent_ratio"] > 1.9  # about 1 / 0.5: the unrelated features explain nothing
    assert got["latent+noisy_ratio"] == pytest.approx(1.0, abs=0.02)
    assert got["views_ratio"] == pytest.approx(2 / 3, abs=0.05)  # 1 - R^2 = 1/3 from both


def test_the_docs_table_is_the_committed_probe():
    """docs/recipe.md's latent-probe table holds the committed runs' ratios to 3 digits."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    rows = [
        json.loads(line)
        for line in (root / "benchmarks/results/latent_probe/Walker2DBulletEnv-v0_s0.jsonl")
        .read_text()
        .splitlines()
    ]
    docs = (root / "docs/recipe.md").read_text()
    table = docs[docs.index("| frames | gated Kalman step") :].split("\n\n")[0]
    for frames in sorted({r["frames"] for r in rows}):
        (gated,) = (r for r in rows if r["frames"] == frames and r["run"].startswith("no_bisim"))
        (control,) = (r for r in rows if r["frames"] == frames and r["run"].startswith("sac_enc"))
        cells = [gated["latent_ratio"], gated["theta_ratio"], control["latent_ratio"]]
        label = "0 (untrained)" if frames == 0 else f"{frames // 1000}k"
        assert f"| {label} | " + " | ".join(f"{v:.3f}" for v in cells) + " |" in table
