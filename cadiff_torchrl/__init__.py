"""cadiff_torchrl: CaDiff as TorchRL building blocks.

The public API lives here; sub-packages hold no re-export lists.
"""

from __future__ import annotations

from cadiff_torchrl import keys
from cadiff_torchrl._utils import frozen_parameters

# --- diffusion maths: the noise schedule and the samplers ---
from cadiff_torchrl.diffusion.samplers import ddim_sample, ddpm_sample, diffuse_forward
from cadiff_torchrl.diffusion.schedule import NoiseSchedule

# --- env -> transforms: perturbation, masking, clean copies, history window, carry ---
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.envs.factory import make_env
from cadiff_torchrl.envs.history import (
    DEFAULT_HISTORY,
    HistoryWindow,
    encoder_transforms,
    history_from_trajectory,
    next_history,
)
from cadiff_torchrl.envs.perturbation import Perturbation
from cadiff_torchrl.envs.pomdp import POMDP_PRESETS
from cadiff_torchrl.envs.seeding import PerturbedEnv, seed_transforms
from cadiff_torchrl.envs.transforms import (
    CleanCopy,
    GaussianNoise,
    ObservationDropout,
    ObservationMask,
    UniformNoise,
)

# --- metrics: Wasserstein distances and the exact tabular bisimulation metric ---
from cadiff_torchrl.metrics.tabular import bisimulation_metric, policy_evaluation, value_iteration
from cadiff_torchrl.metrics.wasserstein import (
    diagonal_gaussian_w2,
    empirical_w1_1d,
    gaussian_w2,
    point_mass_w2,
    sample_mean_std,
)

# --- modules: the encoder zeta, the denoisers theta / phi and their networks ---
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.encoder import WindowGRUEncoder, encode_transitions, make_encoder
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator, latent_noise_response
from cadiff_torchrl.modules.recurrent_encoder import RecurrentGRUEncoder, make_recurrent_encoder
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet

# --- objectives: the ADM loss and the bisimulation losses ---
from cadiff_torchrl.objectives.adm import ADMLoss
from cadiff_torchrl.objectives.bisimulation import (
    BisimulationLoss,
    PairwiseBisimulationLoss,
    conditional_samples,
)
from cadiff_torchrl.objectives.dbc import DBCBisimulationLoss, GaussianTransitionModel
from cadiff_torchrl.replay import BlockSampler

__all__ = [
    "DEFAULT_HISTORY",
    "POMDP_PRESETS",
    "ADMLoss",
    "AsyncDiffusionDenoiser",
    "BisimulationLoss",
    "BlockSampler",
    "CarryForward",
    "CleanCopy",
    "DBCBisimulationLoss",
    "GaussianNoise",
    "GaussianTransitionModel",
    "HistoryWindow",
    "LatentNoiseEstimator",
    "NoiseSchedule",
    "ObservationDropout",
    "ObservationMask",
    "PairwiseBisimulationLoss",
    "Perturbation",
    "PerturbedEnv",
    "RecurrentGRUEncoder",
    "ResidualMLPScoreNet",
    "UNet1DScoreNet",
    "UniformNoise",
    "WindowGRUEncoder",
    "bisimulation_metric",
    "conditional_samples",
    "ddim_sample",
    "ddpm_sample",
    "diagonal_gaussian_w2",
    "diffuse_forward",
    "empirical_w1_1d",
    "encode_transitions",
    "encoder_transforms",
    "frozen_parameters",
    "gaussian_w2",
    "history_from_trajectory",
    "keys",
    "latent_noise_response",
    "make_encoder",
    "make_env",
    "make_recurrent_encoder",
    "next_history",
    "point_mass_w2",
    "policy_evaluation",
    "sample_mean_std",
    "seed_transforms",
    "value_iteration",
]
