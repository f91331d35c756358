"""The committed campaign (benchmarks/results/campaign): a run's first two evaluations
reproduce bit-identically from its committed config (slow: reruns the first two evaluations
of one run of the fastest variant)."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from recipes.sac_cadiff import main

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "campaign"


def committed(variant: str) -> list[Path]:
    return sorted(p.parent for p in RESULTS.glob(f"{variant}_*/config.yaml"))


@pytest.mark.slow
def test_a_committed_run_reproduces_its_first_two_evaluations(tmp_path):
    runs = committed("sac")
    assert runs, f"no committed sac run under {RESULTS}"
    folder = runs[0]
    cfg = OmegaConf.load(folder / "config.yaml")
    frames = 2 * cfg.eval.every_frames
    cfg.collector.total_frames = frames
    cfg.resume = cfg.code_commit = None  # the code under test records its own commit
    cfg.logger.log_dir = str(tmp_path)
    main(cfg)
    for name in ("return_clean", "return_perturbed"):
        rerun = (tmp_path / folder.name / "scalars" / "eval" / f"{name}.csv").read_text()
        rows = (folder / "scalars" / "eval" / f"{name}.csv").read_text().splitlines()
        assert rerun.splitlines() == rows[:2], name
