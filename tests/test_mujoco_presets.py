"""-P / -V presets of Gymnasium's MuJoCo v5 locomotion tasks (skipped without ``mujoco``).

The presets are derived from Gymnasium's documented observation layout; these tests check
that layout against the simulator's own state (``data.qpos`` / ``data.qvel``), then that
the masks keep the base env's values and that the recipe runs on one of them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs import Compose, GymEnv, TransformedEnv, check_env_specs

from cadiff_torchrl import CleanCopy, ObservationMask, make_env
from cadiff_torchrl.envs.pomdp import MUJOCO_PRESETS, NEITHER_P_NOR_V

pytest.importorskip("mujoco")
gym = pytest.importorskip("gymnasium")

#: env id -> (qpos entries left out of the observation, velocity clip of the observation)
LAYOUT = {"Hopper-v5": (1, 10.0), "Walker2d-v5": (1, 10.0), "HalfCheetah-v5": (1, None)}
LAYOUT["Ant-v5"] = (2, None)
ENVS = sorted(MUJOCO_PRESETS)


@pytest.mark.parametrize("env_id", ENVS)
def test_presets_are_the_simulators_positions_and_velocities(env_id):
    obs_dim, presets = MUJOCO_PRESETS[env_id]
    p, v = presets["P"], presets["V"]
    assert not set(p) & set(v)
    assert set(p) | set(v) | set(NEITHER_P_NOR_V.get(env_id, ())) == set(range(obs_dim))
    skipped, clip = LAYOUT[env_id]
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        data = env.unwrapped.data
        qvel = data.qvel if clip is None else np.clip(data.qvel, -clip, clip)
        assert obs.shape == (obs_dim,)
        np.testing.assert_allclose(obs[list(p)], data.qpos[skipped:], rtol=0, atol=1e-12)
        np.testing.assert_allclose(obs[list(v)], qvel, rtol=0, atol=1e-12)
    env.close()


@pytest.mark.parametrize("kind", ["P", "V"])
@pytest.mark.parametrize("env_id", ENVS)
def test_masks_keep_the_base_envs_values(env_id, kind):
    mask = ObservationMask.pomdp(env_id, kind)
    env = TransformedEnv(GymEnv(env_id), Compose(CleanCopy(in_keys=("observation",)), mask))
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    full = td["observation_clean"]
    assert full.shape[-1] == MUJOCO_PRESETS[env_id][0]
    assert torch.equal(td["observation"], full[..., list(mask.keep)])
    env.close()


def test_make_env_on_a_mujoco_task():
    env = make_env("Ant-v5", pomdp="P", obs_noise=0.1, reward_noise=0.1, seed=0)
    assert env.observation_spec["observation"].shape == (13,)
    check_env_specs(env, seed=0)


def test_recipe_runs_on_hopper_v5_p(tmp_path: Path):
    from recipe_helpers import tiny

    from recipes.sac_cadiff import main

    summary = main(tiny(tmp_path, "cadiff", "env.name=Hopper-v5", "env.pomdp=P"))
    assert np.isfinite(summary["eval/return_clean"])
