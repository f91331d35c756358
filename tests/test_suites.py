"""Tasks by the names researchers use: pomdp-baselines' ids and POPGym's (docs/envs.md)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch
from recipe_helpers import tiny
from torchrl.envs.utils import check_env_specs

from cadiff_torchrl import keys, make_env
from cadiff_torchrl.envs.suites import NAMED_TASKS
from recipes.checks import ConfigError, validate
from recipes.sac_cadiff import main


def _rollout(env, steps: int = 10):
    torch.manual_seed(0)
    return env.rollout(steps, break_when_any_done=False)


def test_a_pomdp_baselines_id_is_the_pybullet_task_with_its_mask():
    assert NAMED_TASKS["WalkerBLT-V-v0"] == ("Walker2DBulletEnv-v0", "V")
    named = make_env("HopperBLT-P-v0", obs_noise=0.1, seed=0)
    plain = make_env("HopperBulletEnv-v0", pomdp="P", obs_noise=0.1, seed=0)
    a, b = _rollout(named), _rollout(plain)
    check_env_specs(named)
    assert a[keys.OBSERVATION].shape[-1] == 9  # Hopper-P keeps 9 of 15 entries
    assert torch.equal(a[keys.OBSERVATION], b[keys.OBSERVATION])  # the same task, exactly
    assert torch.equal(a["next", keys.REWARD], b["next", keys.REWARD])
    assert make_env("HopperBLT-P-v0", pomdp="P").observation_spec == plain.observation_spec
    with pytest.raises(ValueError, match=r"HopperBLT-P-v0.*-P task.*pomdp must be None or 'P'"):
        make_env("HopperBLT-P-v0", pomdp="V")


def test_the_recipe_refuses_a_named_task_with_another_mask(tmp_path: Path):
    validate(tiny(tmp_path, "sac", "env.name=HopperBLT-P-v0"))  # env.pomdp=P agrees
    validate(tiny(tmp_path, "sac", "env.name=HopperBLT-V-v0", "env.pomdp=null"))
    with pytest.raises(ConfigError, match=r"env.pomdp: .*-V task"):
        validate(tiny(tmp_path, "sac", "env.name=HopperBLT-V-v0"))  # the default P
    with pytest.raises(ConfigError, match=r"env.pomdp=null runs a task as the suite gives it"):
        validate(tiny(tmp_path, "sac", "env.name=CartPole-v1"))


POPGYM = "popgym-PositionOnlyPendulumEasy-v0"


def _needs_popgym() -> None:
    """Skip without the extra; never import it here: make_env must (it registers the ids)."""
    if importlib.util.find_spec("popgym") is None:
        pytest.skip("popgym is not installed (pip install -e '.[popgym]')")


def test_a_popgym_id_works_by_its_plain_name_without_extra_mask_or_noise():
    _needs_popgym()
    env = make_env(POPGYM, seed=0)
    check_env_specs(env)
    td = _rollout(env, 5)
    assert td[keys.OBSERVATION].shape == (5, 2)  # POPGym's own partial observation
    # no noise unless asked: the observation is the suite's, untouched
    assert torch.equal(td[keys.OBSERVATION], td[keys.OBSERVATION_CLEAN])
    with pytest.raises(ValueError, match="no POMDP preset"):
        make_env(POPGYM, pomdp="P")


def test_the_recipe_runs_1k_frames_on_a_popgym_task(tmp_path: Path):
    _needs_popgym()
    overrides = [f"env.name={POPGYM}", "env.pomdp=null", "env.obs_noise=0.1"]
    frames = ["collector.total_frames=1000", "eval.every_frames=500", "checkpoint.every_frames=500"]
    frames.append("collector.reseed_every_frames=500")
    summary = main(tiny(tmp_path, "sac_encoder", *overrides, *frames))  # the recurrent control
    assert summary["frames"] == 1000
    assert math.isfinite(summary["eval/return_clean"])


def test_the_default_config_runs_a_task_with_its_own_mask(tmp_path: Path):
    """``env.pomdp=auto`` (the default): a pomdp-baselines id's own mask, none for POPGym's
    ids, "P" for any other; an id with another mask asked for is still refused by name."""
    from recipes.checks import ConfigError, validate
    from recipes.rundir import default_exp_name
    from recipes.sac_cadiff import make_config

    expected = {"WalkerBLT-V-v0": "V", "HopperBLT-P-v0": "P", POPGYM: None, "AntBulletEnv-v0": "P"}
    for name, mask in expected.items():
        cfg = make_config("default", [f"env.name={name}"])
        assert cfg.env.pomdp == "auto"
        folder = default_exp_name(cfg)
        validate(cfg)
        assert cfg.env.pomdp == mask, name
        assert folder == default_exp_name(cfg)  # the folder names the mask it runs with
    with pytest.raises(ConfigError, match=r"env\.pomdp"):
        validate(make_config("default", ["env.name=WalkerBLT-V-v0", "env.pomdp=P"]))
