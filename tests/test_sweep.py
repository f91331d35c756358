"""Sweeps: the ``method`` group and the campaign's experiment config, composed by hydra as the
command line does; a ``submitit_local`` multirun of two tiny runs (slow)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf
from recipe_helpers import TINY

from recipes.checks import validate
from recipes.config import CONF_DIR, METHOD_GROUPS, PRESETS, compose, grid_overrides
from recipes.rundir import default_exp_name
from recipes.sac_cadiff import make_config
from recipes.tables import grid_runs, variant_label

ROOT = Path(__file__).resolve().parents[1]


def plain(cfg) -> dict:
    """The config's fields (hydra drops the ``defaults`` list from a composed config)."""
    fields = OmegaConf.to_container(cfg, resolve=False)
    assert isinstance(fields, dict)
    fields.pop("defaults", None)
    return fields


@pytest.mark.parametrize("method", ["sac", "cadiff", "paper", "td3_gru"])
def test_method_composes_as_make_config_builds_it(method):
    overrides = ["collector.total_frames=50000", "seed=2"]
    composed = compose([f"+method={method}", *overrides])
    built = make_config("default", overrides, method=method)
    assert plain(composed) == plain(built)


def test_method_paper_is_the_paper_preset_method_at_the_run_budget():
    cfg = make_config("default", ["collector.total_frames=50000"], method="paper")
    paper = make_config("paper")
    for group in METHOD_GROUPS:
        assert OmegaConf.select(cfg, group) == OmegaConf.select(paper, group), group
    assert cfg.collector.total_frames == 50_000
    assert cfg.eval == make_config("default").eval  # the default schedule, not the paper's
    assert variant_label(cfg) == "cadiff[paper]"
    assert set(PRESETS["paper"]) - set(METHOD_GROUPS) == {
        "collector",
        "buffer",
        "eval",
        "checkpoint",
    }


#: tier 1 and tier 2's experiments (docs/campaign.md) -> what each changes from tier 1's config
CAMPAIGN = {
    "campaign_tier1": {},
    "campaign_tier2_v": {"env.pomdp": "V"},
    "campaign_tier2_baselines": {},
    "campaign_tier2_ablations": {},
    "campaign_tier2_noise01": {"env.obs_noise": 0.1, "env.reward_noise": 0.1},
    "campaign_tier2_150k": {
        "collector.total_frames": 150_000,
        "logger.log_dir": "runs/campaign_150k",
    },
    "campaign_headroom_reward": {"env.reward_noise": 0.0},
    "campaign_headroom_obs": {"env.obs_noise": 0.0},
    "campaign_mechanism_theta": {
        "collector.total_frames": 15_000,
        "logger.log_dir": "runs/mechanism",
    },
    "campaign_mechanism_theta_obs": {
        "collector.total_frames": 15_000,
        "logger.log_dir": "runs/mechanism",
    },
    "campaign_mechanism_theta_latent": {
        "collector.total_frames": 15_000,
        "logger.log_dir": "runs/mechanism",
    },
    "campaign_tier2_denoiser": {},
    "campaign_tier2_denoiser_controls": {},
    "campaign_tier2_denoiser_noise01": {"env.obs_noise": 0.1, "env.reward_noise": 0.1},
    "campaign_tier2_denoiser_150k": {
        "collector.total_frames": 150_000,
        "logger.log_dir": "runs/campaign_150k",
    },
}
TIER_1 = {
    "env.pomdp": "P",
    "env.obs_noise": 0.5,
    "env.reward_noise": 0.5,
    "collector.total_frames": 50_000,
    "logger.log_dir": "runs/campaign",
}


def test_every_campaign_experiment_is_listed_here():
    files = {p.stem for p in (CONF_DIR / "experiment").glob("campaign_*.yaml")}
    assert files == set(CAMPAIGN)


@pytest.mark.parametrize("experiment", CAMPAIGN)
def test_a_campaign_composes_tier_1s_schedule_for_every_method(experiment):
    """Every method of an experiment gets the same frames, warm-up, evaluations, checkpoints
    and buffer, and each job's config is tier 1's for the same method, task and seed but for
    the fields the experiment names; the paper's method, the slowest, runs last."""
    grid = OmegaConf.load(CONF_DIR / "experiment" / f"{experiment}.yaml").hydra.sweeper.params
    if experiment == "campaign_tier2_v":  # tier 1's grid on the -V tasks
        assert (
            grid
            == OmegaConf.load(CONF_DIR / "experiment" / "campaign_tier1.yaml").hydra.sweeper.params
        )
    methods = grid["+method"].split(",")
    assert "paper" not in methods[:-1]
    schedules = set()
    for method in methods:
        cfg = compose([f"+experiment={experiment}", f"+method={method}"])
        assert cfg.resume == "auto"
        schedules.add(
            OmegaConf.to_yaml(
                OmegaConf.masked_copy(cfg, ["collector", "eval", "checkpoint", "buffer"])
            )
        )
    assert len(schedules) == 1, schedules
    expected = {**TIER_1, **CAMPAIGN[experiment]}
    schedule = OmegaConf.create(schedules.pop())
    assert schedule.collector.total_frames == expected["collector.total_frames"]
    # a run evaluates at its end too: on a multiple of the period, a longer run's first
    # evaluations are a shorter run's (test_campaign_results holds the 150k runs to it)
    assert schedule.collector.total_frames % schedule.eval.every_frames == 0
    jobs = grid_overrides(experiment)
    assert len(jobs) == len(methods) * len(grid["env.name"].split(",")) * len(
        grid["seed"].split(",")
    )
    for job in jobs:  # seed 0's jobs: one per method and task (the seed only sets the seed)
        if "seed=0" not in job:
            continue
        cfg = compose(job)
        assert {k: OmegaConf.select(cfg, k) for k in expected} == expected
        base = compose([*job[:-1], "+experiment=campaign_tier1"])
        for field, value in CAMPAIGN[experiment].items():
            OmegaConf.update(base, field, value)
        assert plain(cfg) == plain(base), job


def test_the_campaign_experiments_write_disjoint_run_folders():
    """All but the 150k and the mechanism runs (the headroom runs included) log into
    runs/campaign (their runs are committed side by side under benchmarks/results/campaign),
    those into their own: no two jobs share a folder."""
    folders = []
    for experiment in CAMPAIGN:
        log_dir = compose(grid_overrides(experiment)[0]).logger.log_dir
        folders += [(log_dir, name) for name in grid_runs(experiment, ROOT)[0]]
    expected = 36 + 36 + 18 + 9 + 24 + 6 + 9 + 9 + 6 + 9 + 6 + 15 + 12 + 30 + 3
    assert len(folders) == len(set(folders)) == expected


def test_the_control_comparison_runs_each_option_in_its_own_folder_on_one_schedule():
    grid = OmegaConf.load(CONF_DIR / "experiment" / "control.yaml").hydra.sweeper.params
    names, schedules = set(), set()
    for method in grid["+method"].split(","):
        cfg = compose(["preset=pendulum", "+experiment=control", f"+method={method}"])
        validate(cfg)  # td3_gru's 4,096-row first batch fits the warm-up
        names.add(default_exp_name(cfg))
        schedules.add(OmegaConf.to_yaml(OmegaConf.masked_copy(cfg, ["collector", "eval"])))
    assert len(names) == 4 and len(schedules) == 1, (names, schedules)


@pytest.mark.slow
def test_submitit_local_multirun_of_two_tiny_runs_resumes_on_relaunch(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    command = [
        sys.executable,
        str(ROOT / "recipes" / "sac_cadiff.py"),
        "-m",
        "hydra/launcher=submitit_local",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "hydra.launcher.timeout_min=10",
        "preset=pendulum",
        "variant=sac,sac_encoder",
        "resume=auto",
        *TINY,
        f"logger.log_dir={tmp_path / 'runs'}",
    ]
    first = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    summaries = sorted((tmp_path / "runs").glob("*/summary.json"))
    assert [p.parent.name.split("_Pendulum")[0] for p in summaries] == ["sac", "sac_encoder"]
    again = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    logs = "".join(p.read_text() for p in (tmp_path / "sweep").rglob("*_log.out"))
    assert logs.count("finished at 400 frames: skipped") == 2
