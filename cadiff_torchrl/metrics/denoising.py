"""What an update logs of the front-end's denoisers: how much theta and phi change their
inputs, and the settings in use (theta's delta or the Kalman step's mean gain, the latent
noise estimate, phi's delta). Detached; no clean copy is read."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase

from cadiff_torchrl import keys
from cadiff_torchrl.modules.kalman import KalmanStep

if TYPE_CHECKING:
    from cadiff_torchrl.frontend import CaDiffFrontEnd

__all__ = ["denoising_diagnostics"]


def denoising_diagnostics(
    frontend: CaDiffFrontEnd, theta_io: TensorDictBase, reward: torch.Tensor, r_hat: torch.Tensor
) -> dict[str, torch.Tensor]:
    """``theta_io`` holds theta's input and its output ``keys.STATE_DENOISED``."""
    out: dict[str, torch.Tensor] = {}
    theta, phi, estimator = frontend.theta, frontend.phi, frontend.noise_estimator
    if theta is not None:
        x = theta_io.get(theta.in_keys[0]).detach()
        change = (theta_io.get(keys.STATE_DENOISED).detach() - x).norm(dim=-1)
        out["denoise_state_rel"] = (change / x.norm(dim=-1).clamp_min(1e-8)).mean()
        if isinstance(theta, KalmanStep):
            out["kalman_gain"] = theta.gain.mean()
        else:
            out["delta_state"] = theta.delta_step.detach().float()
    if estimator is not None:
        out["latent_noise_std"] = torch.tensor(estimator.noise_std).nan_to_num()
        out["latent_noise_top3"] = torch.tensor(estimator.top_share(3))
    if phi is not None:
        out["denoise_reward_abs"] = (r_hat - reward).abs().mean()
        out["delta_reward"] = phi.delta_step.detach().float()
    return out
