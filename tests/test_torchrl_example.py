"""The plain-TorchRL SAC example runs end to end and logs both returns."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from recipes.torchrl_sac_example import main


def _values(path: Path) -> list[float]:
    with path.open() as f:
        return [float(row[1]) for row in csv.reader(f)]


def test_example_runs_and_logs_the_perturbed_and_the_clean_return(tmp_path: Path):
    summary = main(["--frames", "1200", "--eval-every", "600", "--log-dir", str(tmp_path)])
    assert summary["frames"] == 1200
    scalars = tmp_path / "sac_perturbed_pomdp" / "scalars"
    for split in ("train", "eval"):
        perturbed = _values(scalars / split / "return_perturbed.csv")
        clean = _values(scalars / split / "return_clean.csv")
        assert len(perturbed) == len(clean) >= 2, split
        assert all(math.isfinite(v) for v in perturbed + clean)
        assert perturbed != clean  # reward noise 0.1: the two returns differ
    assert summary["eval/return_clean"] == _values(scalars / "eval" / "return_clean.csv")[-1]
