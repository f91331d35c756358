"""What a run draws does not depend on its checkpoints: runs that checkpoint at different
multiples of ``collector.reseed_every_frames`` (or not at all) log identical scalars; a
checkpoint period off the segment boundaries is refused by name; every run records the
machine it ran on (docs/recipe.md, "What reproduces where")."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from recipe_helpers import tiny

from recipes.config import load_run_config
from recipes.machine import PACKAGES, machine_table
from recipes.sac_cadiff import main, make_config

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "campaign"


def scalars(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): p.read_text() for p in sorted(folder.rglob("scalars/**/*.csv"))
    }


def test_the_checkpoint_period_does_not_change_a_run(tmp_path):
    """Pendulum-P, three 200-frame segments: checkpoints after every segment, every second one,
    or none give the same scalars, train and eval (before the reseed period was its own
    setting, each checkpoint started a segment: these runs drew different noise)."""
    logged = {}
    for every in (200, 400, 0):
        folder = tmp_path / f"every{every}"
        cfg = tiny(
            folder,
            "sac_encoder",  # the recurrent encoder's blocks: the most the buffer keeps
            "collector.total_frames=600",
            f"checkpoint.every_frames={every}",
            "logger.exp_name=run",
        )
        main(cfg)
        logged[every] = scalars(folder / "run")
        assert (folder / "run" / "checkpoint.pt").is_file() == (every > 0)
    assert logged[200]["scalars/eval/return_clean.csv"].count("\n") == 3
    assert logged[200] == logged[400] == logged[0]


def test_a_summary_records_the_machine_and_tables_list_it(tmp_path, capsys):
    main(tiny(tmp_path, "sac", "logger.exp_name=run"))
    recorded = json.loads((tmp_path / "run" / "summary.json").read_text())["machine"]
    assert recorded["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert recorded["threads"] == torch.get_num_threads() == 1  # the recipe's threads=1
    assert recorded["torch"] == torch.__version__
    assert set(PACKAGES) <= set(recorded)
    assert "not installed" not in [recorded[p] for p in PACKAGES if p != "torch"]
    table = machine_table(tmp_path)
    assert f"| run | {recorded['cpu_capability']} | {recorded['cpu_model']} | 1 |" in table


def test_a_config_from_before_the_reseed_period_keeps_its_segments():
    """A committed run's config (written before the option) loads with its checkpoint period
    as its reseed period: the segments it ran, so it reruns as it ran."""
    configs = sorted(RESULTS.glob("*/config.yaml"))
    assert configs
    for path in configs:
        cfg = load_run_config(path)
        assert cfg.collector.reseed_every_frames == cfg.checkpoint.every_frames == 5_000, path
    assert make_config("default").collector.reseed_every_frames == 10_000
    assert make_config("paper").collector.reseed_every_frames == 50_000


@pytest.mark.slow
def test_the_checkpoint_period_does_not_change_a_bullet_run(tmp_path):
    """Hopper-P, sac, two 1,000-frame segments: checkpoints every 1k, every 2k, none."""
    logged = {}
    for every in (1000, 2000, 0):
        cfg = make_config(
            "default",
            [
                "variant=sac",
                "collector.total_frames=2000",
                "collector.init_random_frames=500",
                "collector.reseed_every_frames=1000",
                f"checkpoint.every_frames={every}",
                "eval.every_frames=1000",
                "eval.episodes=1",
                "eval.max_steps=200",
                "logger.progress_bar=false",
                f"logger.log_dir={tmp_path / str(every)}",
                "logger.exp_name=run",
            ],
        )
        main(cfg)
        logged[every] = scalars(tmp_path / str(every) / "run")
    assert logged[1000]["scalars/eval/return_clean.csv"].count("\n") == 2
    assert logged[1000] == logged[2000] == logged[0]
