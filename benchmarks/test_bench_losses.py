"""pytest-benchmark unit benchmarks of every loss module (TorchRL ``benchmarks/`` style).

    python -m pytest benchmarks/test_bench_losses.py --benchmark-only

Not collected by the default test run (``testpaths = ["tests"]``). One benchmark per
loss, forward-only and forward+backward, parametrised by batch size and compile on/off;
shapes are Hopper-P's (obs 9, action 3, latent 16, window 16), networks the defaults.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SACLoss

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    BisimulationLoss,
    DBCBisimulationLoss,
    GaussianTransitionModel,
    NoiseSchedule,
    PairwiseBisimulationLoss,
    ResidualMLPScoreNet,
    keys,
    make_encoder,
)
from recipes.agent import Agent
from recipes.builders import EnvStats
from recipes.sac_cadiff import make_config
from recipes.settings import resolve_run

OBS, ACT, LATENT, H = 9, 3, 16, 16
BATCHES = [64, 256]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _denoiser(x_dim: int, in_key, out_key) -> AsyncDiffusionDenoiser:
    net = ResidualMLPScoreNet(x_dim=x_dim, guidance_dim=LATENT + ACT, hidden_dim=64)
    return AsyncDiffusionDenoiser(
        network=net, schedule=NoiseSchedule(), in_key=in_key, out_key=out_key, delta=2
    )


def _batch(n: int) -> TensorDict:
    row = OBS + ACT + 1
    window = torch.cat([torch.randn(n, H, row - 1), torch.ones(n, H, 1)], -1)
    return TensorDict(
        {
            keys.HISTORY: window,
            keys.OBSERVATION: torch.randn(n, LATENT),
            keys.LATENT: torch.randn(n, LATENT, requires_grad=True),
            keys.STATE_DENOISED: torch.randn(n, LATENT),
            keys.PREV_STATE_DENOISED: torch.randn(n, LATENT),
            keys.PREV_ACTION: torch.rand(n, ACT) * 2 - 1,
            keys.ACTION: torch.rand(n, ACT) * 2 - 1,
            keys.REWARD: torch.randn(n, 1),
            keys.REWARD_DENOISED: torch.randn(n, 1),
            "target_state": torch.randn(n, 2, LATENT),
            "predicted_state": torch.randn(n, 2, LATENT, requires_grad=True),
            "target_reward": torch.randn(n, 2, 1),
            "predicted_reward": torch.randn(n, 2, 1, requires_grad=True),
            "next_state": torch.randn(n, 2, LATENT),
            keys.NEXT: {
                keys.HISTORY: window,
                keys.OBSERVATION: torch.randn(n, LATENT),
                keys.LATENT: torch.randn(n, LATENT),
                keys.REWARD: torch.randn(n, 1),
                keys.DONE: torch.zeros(n, 1, dtype=torch.bool),
                keys.TERMINATED: torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _sac() -> SACLoss:
    """The recipe's SAC (``variant=sac``: TorchRL's ``SACLoss``, 2x256 actor and twin critics)
    on a 16-dim state, the width of the latent the other losses read."""
    cfg = make_config("default", ["variant=sac"])
    stats = EnvStats(
        obs_loc=(0.0,) * LATENT,
        obs_scale=(1.0,) * LATENT,
        reward_scale=1.0,
        action_low=(-1.0,) * ACT,
        action_high=(1.0,) * ACT,
    )
    return Agent(cfg, stats, resolve_run(cfg)).rl_loss


def _losses():
    encoder = make_encoder(OBS, ACT, latent_dim=LATENT)
    theta = _denoiser(LATENT, keys.LATENT, keys.STATE_DENOISED)
    return {
        "sac": _sac(),
        "adm": ADMLoss(theta),
        "bisim_paper": BisimulationLoss(),  # on drawn samples (M = 2)
        "bisim_pairwise": PairwiseBisimulationLoss(),
        "dbc": DBCBisimulationLoss(
            encoder,
            GaussianTransitionModel(latent_dim=LATENT, action_dim=ACT),
            nn.Linear(LATENT, 1),
            gamma=0.99,
        ),
    }


def _total(out: TensorDict) -> torch.Tensor:
    return sum(v for k, v in out.items() if k.startswith("loss_"))


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compile"])
@pytest.mark.parametrize("backward", [False, True], ids=["fwd", "fwd_bwd"])
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("name", ["sac", "adm", "bisim_paper", "bisim_pairwise", "dbc"])
def test_loss(benchmark, name, batch, backward, compiled):
    loss = _losses()[name]
    td = _batch(batch)
    fn = torch.compile(loss) if compiled else loss

    def step():
        out = fn(td.clone(False))
        if backward:
            _total(out).backward()
        return out

    for _ in range(3):  # warm-up (and compilation)
        step()
    benchmark(step)
