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


HISTORY = ROOT / "benchmarks" / "results" / "obs_denoisers_history"


def test_more_history_does_not_help_the_kalman_step_offline():
    """docs/recipe.md's history table is the committed runs', and what its text says holds:
    the Kalman step's information ratio rises with the window (4 < 8 < 16) and the whole
    history through a GRU is worse than all three; one data draw (the window-4 rows of the
    two window-4 runs are equal)."""
    doc = (ROOT / "docs" / "recipe.md").read_text()
    shown = doc.split("<!-- obs-denoisers-history: start -->")[1]
    assert shown.split("<!-- obs-denoisers-history: end -->")[0].strip() == table(HISTORY)
    runs = [json.loads(p.read_text()) for p in sorted(HISTORY.glob("*.json"))]
    rows = [{r["denoiser"]: r["information_ratio"] for r in run["rows"]} for run in runs]
    by_window = {run["window"]: row["kalman"] for run, row in zip(runs, rows, strict=True)}
    assert by_window[4] < by_window[8] < by_window[16]
    gru = {row["kalman_gru"] for row in rows if "kalman_gru" in row}
    assert len(gru) == 1 and gru.pop() > by_window[16]
    window_4 = {row["kalman"] for run, row in zip(runs, rows, strict=True) if run["window"] == 4}
    assert len(window_4) == 1


REPLAY = ROOT / "benchmarks" / "results" / "obs_denoisers_replay"


def test_on_a_runs_replay_the_kalman_step_beats_adm_offline():
    """docs/recipe.md's replay table is the committed run's, and what its text says holds:
    trained on a run's first 15k replayed frames both denoisers keep little (information
    ratio above 0.8), on all 50k the Kalman step gains (below its ratio from the policy's own
    steps) and beats ADM, which beats it on the policy's own steps."""
    doc = (ROOT / "docs" / "recipe.md").read_text()
    shown = doc.split("<!-- obs-denoisers-replay: start -->")[1]
    assert shown.split("<!-- obs-denoisers-replay: end -->")[0].strip() == table(REPLAY)
    (run,) = [json.loads(p.read_text()) for p in REPLAY.glob("*.json")]
    info = {r["denoiser"]: r["information_ratio"] for r in run["rows"]}
    assert info["adm"] < info["kalman"]
    assert min(info["adm, replay 0:15000"], info["kalman, replay 0:15000"]) > 0.8
    assert info["kalman, replay 0:50000"] < info["adm, replay 0:50000"]
    assert info["kalman, replay 0:50000"] < info["kalman"]
