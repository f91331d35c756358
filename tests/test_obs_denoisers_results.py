"""docs/recipe.md's table of the offline observation denoisers is the committed results'
(``benchmarks/experiments/obs_denoisers_table.py``), and what the text says of them holds."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.experiments.obs_denoisers_table import table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "obs_denoisers"


def test_the_docs_table_is_the_committed_results():
    doc = (ROOT / "docs" / "recipe.md").read_text()
    shown = doc.split("<!-- obs-denoisers: start -->")[1].split("<!-- obs-denoisers: end -->")[0]
    assert shown.strip() == table(RESULTS)


def test_adm_is_below_the_kalman_step_and_sure_tracks_the_clean_copies():
    runs = [json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))]
    assert len(runs) == 6  # three tasks, two data sources
    for run in runs:
        rows = {r["denoiser"]: r for r in run["rows"]}
        assert rows["adm"]["information_ratio"] < rows["kalman"]["information_ratio"] < 1
        assert rows["shrinkage"]["information_ratio"] >= 1 - 1e-3  # an affine map at best
        for row in rows.values():
            assert abs(row["sure_ratio"] - row["mse_ratio"]) < 0.01
        assert run["kalman_gain_from_training_steps"] < 0.01 < run["kalman_gain_mean"]
