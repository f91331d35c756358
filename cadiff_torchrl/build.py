"""Build a CaDiff front-end, and the loss that puts it in front of a TorchRL loss, from an
:class:`~cadiff_torchrl.spec.AgentSpec`::

    spec = AgentSpec()  # our CaDiff: recurrent zeta, theta on its latent, phi, the bisim
    loss = build_cadiff(spec, obs_dim, action_dim, make_sac, obs_noise_std=0.5)

``rl_loss(state_key, state_dim, actor_key)`` builds the TorchRL loss (``SACLoss``,
``TD3Loss``, ...) whose actor and critic read ``state_key`` (``actor_key`` instead for the
actor when the spec gives it its own encoder). The parts are made in a fixed order (zeta,
the actor's zeta, theta, phi, the RL loss, the bisimulation's own models), which fixes the
parameters' initialisation for a seed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import cast

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl.diffusion.schedule import NoiseSchedule
from cadiff_torchrl.envs.previous_window import window_dim
from cadiff_torchrl.frontend import CaDiffFrontEnd
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.encoder import Encoder, make_encoder
from cadiff_torchrl.modules.kalman import KalmanStep, KalmanStepLoss
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator
from cadiff_torchrl.modules.recurrent_encoder import make_recurrent_encoder
from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet, UNet1DScoreNet
from cadiff_torchrl.objectives.adm import ADMLoss
from cadiff_torchrl.objectives.bisimulation import BisimulationLoss, PairwiseBisimulationLoss
from cadiff_torchrl.objectives.cadiff import CaDiffLoss
from cadiff_torchrl.objectives.dbc import DBCBisimulationLoss, GaussianTransitionModel
from cadiff_torchrl.objectives.diffusion_bisimulation import DiffusionBisimulation
from cadiff_torchrl.replay import FrontEndReplayBuffer
from cadiff_torchrl.spec import AgentSpec, DenoiserSpec

__all__ = ["build_cadiff", "build_encoder", "build_replay_buffer"]

#: ``rl_loss(state_key, state_dim, actor_key)`` -> the TorchRL loss behind the front-end.
RLLossFactory = Callable[[NestedKey, int, "NestedKey | None"], LossModule]


def build_encoder(
    spec: AgentSpec,
    obs_dim: int,
    action_dim: int,
    *,
    out_key: NestedKey = keys.LATENT,
    state_keys: tuple[NestedKey, NestedKey] = (keys.RECURRENT_STATE, keys.RECURRENT_STATE_OUT),
) -> Encoder:
    """zeta of ``spec.encoder``, writing ``out_key`` (the recurrent one carries its state under
    ``state_keys``, and reads theta's output with ``spec.theta_first``)."""
    hidden, latent_dim = spec.encoder_hidden, spec.latent_dim
    if spec.encoder == "recurrent":
        zeta = make_recurrent_encoder(
            obs_dim,
            action_dim,
            hidden=hidden,
            latent_dim=latent_dim,
            burn_in=spec.burn_in,
            out_key=out_key,
            state_keys=state_keys,
            obs_key=keys.STATE_DENOISED if spec.theta_first else keys.OBSERVATION,
        )
        return cast(Encoder, zeta)  # the protocol's ``module`` is an nn.Module
    if spec.encoder == "window" and out_key == keys.LATENT:
        window = make_encoder(
            obs_dim, action_dim, hidden=hidden, latent_dim=latent_dim, history=spec.history
        )
        return cast(Encoder, window)
    raise ValueError(
        f"encoder: expected 'recurrent', or 'window' writing keys.LATENT, got {spec.encoder!r} "
        f"writing {out_key!r}"
    )


def _denoiser(
    d: DenoiserSpec,
    *,
    x_dim: int,
    guidance_dim: int,
    in_key: NestedKey,
    out_key: NestedKey,
    noise_std: float,
    guidance_keys: tuple[NestedKey, ...] = (keys.PREV_STATE_DENOISED, keys.PREV_ACTION),
    project: nn.Module | None = None,
    whiten: bool = False,
) -> AsyncDiffusionDenoiser:
    """``d.delta``: an int; ``"auto"``: from ``noise_std`` (the denoiser's own rule);
    ``"estimated"``: 0 until the latent-noise estimate sets it at the first update."""
    if d.network == "unet":
        network: nn.Module = UNet1DScoreNet(x_dim=x_dim, guidance_dim=guidance_dim)
    else:
        network = ResidualMLPScoreNet(x_dim=x_dim, guidance_dim=guidance_dim, hidden_dim=d.hidden)
    delta = 0 if d.delta == "estimated" or not d.denoises else d.delta
    return AsyncDiffusionDenoiser(
        whiten=whiten,
        network=network,
        schedule=NoiseSchedule(num_steps=d.num_steps),
        in_key=in_key,
        guidance_keys=guidance_keys,
        out_key=out_key,
        delta=delta,
        noise_std=noise_std if delta == "auto" else None,
        sampler=d.sampler,
        num_sampling_steps=d.sampling_steps,
        guidance_weight=d.guidance_weight,
        project=project,
    )


def _adm_loss(d: DenoiserSpec | None, denoiser) -> ADMLoss | KalmanStepLoss | None:
    if d is None or denoiser is None:
        return None
    if isinstance(denoiser, KalmanStep):
        return KalmanStepLoss(denoiser)
    return ADMLoss(
        denoiser,
        asynchronous=d.asynchronous,
        k0=d.k0,
        low_step_fraction=d.low_step_fraction,
        term_a_weight=d.term_a_weight,
    )


def _bisim_loss(spec: AgentSpec, encoder, theta, phi, state_dim: int, action_dim: int):
    if spec.bisim == "dbc":
        return DBCBisimulationLoss(
            encoder,
            GaussianTransitionModel(latent_dim=state_dim, action_dim=action_dim),
            nn.Linear(state_dim, 1),
            gamma=spec.gamma,
        )
    if spec.bisim == "paper":
        loss: BisimulationLoss | PairwiseBisimulationLoss = BisimulationLoss(
            state_weight=spec.bisim_state_weight,
            reward_weight=spec.bisim_reward_weight,
            reward=phi is not None,
        )
    elif spec.bisim == "pairwise":
        loss = PairwiseBisimulationLoss(c_r=spec.bisim_c_r, c_s=spec.bisim_c_s, gamma=spec.gamma)
    else:
        return None
    assert spec.theta is not None  # AgentSpec checks it
    return DiffusionBisimulation(
        loss,
        theta,
        phi if spec.bisim == "paper" else None,
        num_samples=spec.bisim_num_samples,
        generation_steps=spec.bisim_generation_steps,
        # term B alone trains the networks only above delta: samples stop there
        end_at_delta=spec.theta.term_a_weight == 0,
    )


def build_cadiff(
    spec: AgentSpec,
    obs_dim: int,
    action_dim: int,
    rl_loss: RLLossFactory,
    *,
    obs_noise_std: float | Sequence[float] = 0.0,
    reward_noise_std: float = 0.0,
) -> CaDiffLoss:
    """The front-end of ``spec`` in front of ``rl_loss``'s TorchRL loss, as one
    :class:`~cadiff_torchrl.objectives.cadiff.CaDiffLoss` (its ``frontend`` acts:
    ``loss.frontend.policy(actor)``, ``loss.frontend.env_transforms(action_dim)``).

    Args:
        spec: what the front-end is made of.
        obs_dim, action_dim: sizes of the (normalised) observation and of the action.
        rl_loss: ``(state_key, state_dim, actor_key) -> LossModule``.
        obs_noise_std: the known observation noise std in the observation's units, one
            value or one per dimension (theta's ``delta="auto"`` and the latent-noise
            estimate read it).
        reward_noise_std: the known reward noise std in the reward's units (phi's "auto").
    """
    encoder = build_encoder(spec, obs_dim, action_dim) if spec.encoder else None
    actor_encoder = None
    if spec.separate_actor_encoder:
        actor_encoder = build_encoder(
            spec,
            obs_dim,
            action_dim,
            out_key=keys.ACTOR_LATENT,
            state_keys=(keys.ACTOR_STATE, keys.ACTOR_STATE_OUT),
        )
    state_dim = spec.state_dim(obs_dim)
    obs_noise = torch.as_tensor(obs_noise_std, dtype=torch.float32).expand(obs_dim)
    guidance_dim = state_dim + action_dim
    theta: AsyncDiffusionDenoiser | KalmanStep | None = None
    if spec.theta is not None:
        latent = spec.theta_space == "latent"
        # the encoder's head is a LayerNorm: clean latents lie on its output sphere
        project = nn.LayerNorm(state_dim, elementwise_affine=False) if latent else None
        x_dim = state_dim if latent else obs_dim
        guidance: tuple[NestedKey, ...] = (keys.PREV_STATE_DENOISED, keys.PREV_ACTION)
        theta_guidance_dim = x_dim + action_dim
        if spec.theta.guidance == "window":
            guidance = (keys.PREV_WINDOW,)
            theta_guidance_dim = window_dim(spec.theta.window, obs_dim, action_dim)
        elif spec.theta.guidance == "latent":  # zeta's previous latent, theta before zeta
            guidance = (keys.PREV_LATENT, keys.PREV_ACTION)
            theta_guidance_dim = spec.latent_dim + action_dim
        if spec.theta.kind == "kalman":  # the control: no diffusion
            theta = KalmanStep(
                x_dim=x_dim,
                guidance_dim=theta_guidance_dim,
                noise_std=obs_noise.tolist(),
                guidance_keys=guidance,
                hidden=spec.theta.hidden,
            )
        else:
            theta = _denoiser(
                spec.theta,
                x_dim=x_dim,
                guidance_dim=theta_guidance_dim,
                in_key=keys.LATENT if latent else keys.OBSERVATION,
                out_key=keys.STATE_DENOISED,
                noise_std=float(obs_noise.mean()),
                guidance_keys=guidance,
                project=project,
                whiten=latent and spec.theta.denoises and spec.theta.whiten,
            )
    phi = None
    if spec.phi is not None:
        phi = _denoiser(
            spec.phi,
            x_dim=1,
            guidance_dim=guidance_dim,
            in_key=keys.REWARD,
            out_key=keys.REWARD_DENOISED,
            noise_std=reward_noise_std,
        )
    estimator = None  # theta's delta follows the latent noise zeta passes (docs/diffusion.md)
    t = spec.theta
    latent_theta = t is not None and spec.theta_space == "latent" and t.denoises
    if t is not None and latent_theta and (t.delta == "estimated" or t.whiten):
        estimator = LatentNoiseEstimator(
            latent_dim=state_dim,
            obs_noise_std=obs_noise.tolist(),
            momentum=spec.noise_momentum,
        )
    actor_key = keys.ACTOR_LATENT if actor_encoder is not None else None
    rl = rl_loss(spec.state_key, state_dim, actor_key)
    frontend = CaDiffFrontEnd(
        encoder=encoder,
        theta=theta,
        phi=phi,
        adm_state_loss=_adm_loss(spec.theta, theta),
        adm_reward_loss=_adm_loss(spec.phi, phi),
        bisim_loss=_bisim_loss(spec, encoder, theta, phi, state_dim, action_dim),
        noise_estimator=estimator,
        zeta_grad=spec.zeta_grad,
        theta_trains_zeta=spec.theta_trains_zeta,
        noise_every=spec.noise_every,
        whiten_reg=spec.whiten_reg,
        target_tau=spec.bisim_target_tau,
        state_on_path=spec.state_on_path if theta is not None else True,
        reward_on_path=spec.reward_on_path if phi is not None else True,
        estimate_delta=t is not None and t.delta == "estimated",
        actor_encoder=actor_encoder,
    )
    return CaDiffLoss(frontend, rl, bisim_weight=spec.bisim_weight)


def build_replay_buffer(
    spec: AgentSpec,
    size: int,
    batch_size: int,
    *,
    memmap: bool = False,
    scratch_dir: str | None = None,
) -> FrontEndReplayBuffer:
    """The replay ``spec``'s encoder reads (``spec.replay``): transitions, or the recurrent
    encoder's blocks of ``burn_in + block_targets`` steps; ``batch_size`` trained transitions."""
    blocks = (spec.burn_in, spec.block_targets) if spec.replay == "blocks" else None
    return FrontEndReplayBuffer(
        size, batch_size, blocks=blocks, memmap=memmap, scratch_dir=scratch_dir
    )
