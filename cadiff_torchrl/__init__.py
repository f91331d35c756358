"""cadiff_torchrl: CaDiff as TorchRL building blocks.

The public API lives here (what the README and the recipes use; test oracles such as the
tabular bisimulation metric and the closed-form Wasserstein distances stay in
``cadiff_torchrl.metrics``); sub-packages hold no re-export lists.
"""

from __future__ import annotations

from cadiff_torchrl import keys

# --- an agent's description (AgentSpec, in .spec) -> its front-end and losses, built ---
from cadiff_torchrl.build import build_cadiff, build_encoder, build_replay_buffer

# --- diffusion maths: the noise schedule (samplers: cadiff_torchrl.diffusion.samplers) ---
from cadiff_torchrl.diffusion.schedule import NoiseSchedule

# --- env -> transforms: perturbation, masking, clean copies, history window, carry ---
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.envs.dropout import ObservationDropout
from cadiff_torchrl.envs.factory import make_env
from cadiff_torchrl.envs.history import HistoryWindow, encoder_transforms, history_from_trajectory
from cadiff_torchrl.envs.perturbation import Perturbation
from cadiff_torchrl.envs.pomdp import POMDP_PRESETS
from cadiff_torchrl.envs.seeding import PerturbedEnv, derive_seed, seed_transforms
from cadiff_torchrl.envs.suites import default_mask, resolve_task
from cadiff_torchrl.envs.transforms import (
    CleanCopy,
    GaussianNoise,
    ObservationMask,
    UniformNoise,
)

# --- the front-end: encoder > theta (> phi) and their losses before any TorchRL loss ---
from cadiff_torchrl.frontend import CaDiffFrontEnd

# --- modules: the encoder zeta, the denoisers theta / phi and their networks ---
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.encoder import Encoder, WindowGRUEncoder, make_encoder
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator
from cadiff_torchrl.modules.recurrent_encoder import RecurrentGRUEncoder, make_recurrent_encoder
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet

# --- objectives: the ADM loss, the bisimulation losses, the front-end and a TorchRL loss as one ---
from cadiff_torchrl.objectives.adm import ADMLoss
from cadiff_torchrl.objectives.bisimulation import (
    BisimulationLoss,
    PairwiseBisimulationLoss,
    check_bisimulation_weights,
)
from cadiff_torchrl.objectives.cadiff import CaDiffLoss, backward
from cadiff_torchrl.objectives.dbc import DBCBisimulationLoss, GaussianTransitionModel
from cadiff_torchrl.objectives.diffusion_bisimulation import (
    DiffusionBisimulation,
    conditional_samples,
)
from cadiff_torchrl.replay import BlockSampler, FrontEndReplayBuffer
from cadiff_torchrl.spec import AgentSpec, DenoiserSpec, gradient_table

__all__ = [
    "POMDP_PRESETS",
    "ADMLoss",
    "AgentSpec",
    "AsyncDiffusionDenoiser",
    "BisimulationLoss",
    "BlockSampler",
    "CaDiffFrontEnd",
    "CaDiffLoss",
    "CarryForward",
    "CleanCopy",
    "DBCBisimulationLoss",
    "DenoiserSpec",
    "DiffusionBisimulation",
    "Encoder",
    "FrontEndReplayBuffer",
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
    "backward",
    "build_cadiff",
    "build_encoder",
    "build_replay_buffer",
    "check_bisimulation_weights",
    "conditional_samples",
    "default_mask",
    "derive_seed",
    "encoder_transforms",
    "gradient_table",
    "history_from_trajectory",
    "keys",
    "make_encoder",
    "make_env",
    "make_recurrent_encoder",
    "resolve_task",
    "seed_transforms",
]
