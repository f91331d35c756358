"""cadiff_torchrl: CaDiff as TorchRL building blocks.

The public API lives here; sub-packages hold no re-export lists.
"""

from __future__ import annotations

from cadiff_torchrl import keys

# --- envs (issue 2) ---
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.envs.factory import make_env
from cadiff_torchrl.envs.pomdp import POMDP_PRESETS
from cadiff_torchrl.envs.transforms import (
    CleanCopy,
    GaussianNoise,
    ObservationDropout,
    ObservationMask,
    UniformNoise,
)
# --- diffusion (issue 3) ---
from cadiff_torchrl.diffusion.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.diffusion.networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.diffusion.samplers import ddim_sample, ddpm_sample, diffuse_forward
from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.objectives.adm import ADMLoss
# --- bisimulation (issue 4) ---
from cadiff_torchrl.bisim.tabular import bisimulation_metric, policy_evaluation, value_iteration
from cadiff_torchrl.bisim.wasserstein import (
    diagonal_gaussian_w2,
    empirical_w1_1d,
    gaussian_w2,
    point_mass_w2,
    sample_mean_std,
)
from cadiff_torchrl.objectives.bisimulation import BisimulationLoss
from cadiff_torchrl.objectives.dbc import DBCBisimulationLoss, GaussianTransitionModel
from cadiff_torchrl.bisim.encoder import (
    WindowGRUEncoder,
    encode_transitions,
    encoder_transforms,
    make_encoder,
)
from cadiff_torchrl.bisim.history import HistoryWindow, history_from_trajectory

__all__ = ["keys"]
