"""The committed campaign (benchmarks/results/campaign): a run's first two evaluations
reproduce bit-identically from its committed config (slow: reruns the first two evaluations
of one run of the fastest variant)."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from recipes.config import load_run_config
from recipes.sac_cadiff import main

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "campaign"


def committed(variant: str) -> list[Path]:
    return sorted(p.parent for p in RESULTS.glob(f"{variant}_*/config.yaml"))


@pytest.mark.slow
def test_a_committed_run_reproduces_its_first_two_evaluations(tmp_path):
    runs = committed("sac")
    assert runs, f"no committed sac run under {RESULTS}"
    folder = runs[0]
    cfg = load_run_config(folder / "config.yaml")  # options added since take their defaults
    frames = 2 * cfg.eval.every_frames
    cfg.collector.total_frames = frames
    cfg.resume = cfg.code_commit = None  # the code under test records its own commit
    cfg.logger.log_dir = str(tmp_path)
    main(cfg)
    for name in ("return_clean", "return_perturbed"):
        rerun = (tmp_path / folder.name / "scalars" / "eval" / f"{name}.csv").read_text()
        rows = (folder / "scalars" / "eval" / f"{name}.csv").read_text().splitlines()
        assert rerun.splitlines() == rows[:2], name


def test_a_committed_config_loads_into_todays_schema(tmp_path):
    """Every committed campaign config loads: what it saved is kept, options added since take
    their defaults; a config without its code commit, or with a field the schema no longer
    has, is refused naming the field."""
    from omegaconf.errors import ConfigKeyError

    from recipes.config import structured

    configs = sorted(RESULTS.glob("*/config.yaml"))
    assert configs, f"no committed run under {RESULTS}"
    defaults = OmegaConf.to_container(structured())
    for path in configs:
        saved = OmegaConf.to_container(OmegaConf.load(path))
        loaded = OmegaConf.to_container(load_run_config(path))
        assert loaded.keys() == defaults.keys()
        for group, value in saved.items():
            if isinstance(value, dict):
                assert {k: loaded[group][k] for k in value} == value, (path, group)
                assert loaded[group].keys() == defaults[group].keys()
            else:
                assert loaded[group] == value, (path, group)
    saved = OmegaConf.load(configs[0])
    OmegaConf.save(
        OmegaConf.masked_copy(saved, [k for k in saved if k != "code_commit"]),
        tmp_path / "old.yaml",
    )
    with pytest.raises(ValueError, match="code_commit: expected the commit"):
        load_run_config(tmp_path / "old.yaml")
    saved.network.retired_option = 1
    OmegaConf.save(saved, tmp_path / "unknown.yaml")
    with pytest.raises(ConfigKeyError, match="retired_option"):
        load_run_config(tmp_path / "unknown.yaml")
