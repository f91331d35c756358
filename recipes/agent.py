"""One variant's agent: the CaDiff front-end (``cadiff_torchrl.frontend``) built from the config,
and the TorchRL loss of ``cfg.algo`` behind it (``recipes/algos.py``).

An update reads, top to bottom (``cadiff_torchrl.objectives.cadiff.CaDiffLoss``)::

    loss_td = agent.loss(batch)   # front-end (states, reward, ADM, bisimulation) + RL loss
    agent.loss.backward(loss_td)  # each loss reaches only its gradient-table groups
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    BisimulationLoss,
    DBCBisimulationLoss,
    DiffusionBisimulation,
    Encoder,
    GaussianTransitionModel,
    LatentNoiseEstimator,
    NoiseSchedule,
    PairwiseBisimulationLoss,
    ResidualMLPScoreNet,
    UNet1DScoreNet,
    keys,
    make_encoder,
    make_recurrent_encoder,
)
from cadiff_torchrl.frontend import CaDiffFrontEnd, state_key
from cadiff_torchrl.objectives.cadiff import CaDiffLoss
from recipes.algos import make_rl_parts, rl_groups
from recipes.builders import EnvStats
from recipes.settings import ESTIMATED, resolve
from recipes.variants import Components, components_of, gradient_table


class Agent(nn.Module):
    """All trainable parts of one variant, built from the config and the env's statistics.

    Args:
        cfg: the recipe config.
        stats: the run's :class:`~recipes.builders.EnvStats` (sizes, action bounds, and the
            normalisation that ``delta="auto"`` reads the noise std in).
    """

    def __init__(self, cfg, stats: EnvStats) -> None:
        super().__init__()
        self.cfg = cfg
        self.parts: Components = components_of(cfg)  # the one resolution of the variant
        # theta's and phi's delta, whitening, what RL reads
        self.settings = settings = resolve(cfg, self.parts)
        self.table = gradient_table(cfg.zeta_grad)
        net = cfg.network
        self.obs_dim, self.action_dim = stats.obs_dim, stats.action_dim
        # the state the policy reads: the latent with an encoder, else the observation
        self.state_dim = net.latent_dim if self.parts.encoder else stats.obs_dim
        # Built in this order (zeta, the actor's own zeta, theta, phi, actor, critic, DBC's
        # models): it fixes the parameters' initialisation for a seed.
        encoder: Encoder | None = None
        sizes = dict(hidden=net.encoder_hidden, latent_dim=net.latent_dim)
        if self.parts.encoder == "recurrent":
            encoder = make_recurrent_encoder(
                self.obs_dim, self.action_dim, burn_in=cfg.buffer.burn_in, **sizes
            )
        elif self.parts.encoder == "window":
            encoder = make_encoder(self.obs_dim, self.action_dim, history=net.history, **sizes)
        actor_encoder = self._actor_encoder(sizes) if net.separate_encoders else None
        obs_std = settings.get("theta.known_obs_noise", 0.0)  # raw units: normalised below
        reward_std = settings.get("phi.known_reward_noise", 0.0)
        obs_noise = torch.as_tensor(obs_std) / torch.tensor(stats.obs_scale)
        theta = self._state_denoiser(obs_noise)
        phi = self._reward_denoiser(reward_std / stats.reward_scale)
        estimator = None  # theta's delta follows the latent noise zeta passes (docs/diffusion.md)
        if settings.get("theta.noise_estimate"):
            estimator = LatentNoiseEstimator(
                latent_dim=self.state_dim,
                obs_noise_std=obs_noise.tolist(),
                momentum=cfg.adm.noise_momentum,
            )
        state_on_path = bool(settings.get("theta.on_path", True))
        key = state_key(encoder=encoder is not None, theta=theta is not None and state_on_path)
        rl = make_rl_parts(
            cfg,
            in_key=key,
            state_dim=self.state_dim,
            action_spec=stats.action_spec(cfg.device),
            actor_key=keys.ACTOR_LATENT if actor_encoder is not None else None,
        )
        self.actor, self.acting_actor = rl.actor, rl.acting_actor
        self.target_updater = rl.target_updater
        frontend = CaDiffFrontEnd(
            encoder=encoder,
            theta=theta,
            phi=phi,
            adm_state_loss=self._adm_loss(theta),
            adm_reward_loss=self._adm_loss(phi),
            bisim_loss=self._bisim_loss(encoder, theta, phi),
            noise_estimator=estimator,
            zeta_grad=cfg.zeta_grad,
            noise_every=cfg.adm.noise_every,
            whiten_reg=cfg.adm.whiten_reg,
            target_tau=cfg.bisim.target_tau,
            state_on_path=state_on_path,
            reward_on_path=bool(settings.get("phi.on_path", True)),
            estimate_delta=settings.get("theta.delta") == ESTIMATED,
            actor_encoder=actor_encoder,
        )
        self.loss = CaDiffLoss(frontend, rl.loss, bisim_weight=self._bisim_weight())

    # ------------------------------------------------------------------ builders
    def _actor_encoder(self, sizes: dict) -> Encoder:
        """The actor's own recurrent encoder: the critic's sizes, its latent and carried state
        under the actor's keys."""
        return make_recurrent_encoder(
            self.obs_dim,
            self.action_dim,
            burn_in=self.cfg.buffer.burn_in,
            out_key=keys.ACTOR_LATENT,
            state_keys=(keys.ACTOR_STATE, keys.ACTOR_STATE_OUT),
            **sizes,
        )

    def _denoiser(
        self, *, x_dim: int, in_key, out_key, delta, noise_std=None, project=None, whiten=False
    ) -> AsyncDiffusionDenoiser:
        """``delta``: an int, or ``"auto"`` with the known ``noise_std`` (the denoiser's own
        rule, ``NoiseSchedule.delta_for_std``: the one resolution of ``adm.delta=auto``)."""
        adm = self.cfg.adm
        guidance_dim = self.state_dim + self.action_dim
        if adm.network == "unet":
            network: nn.Module = UNet1DScoreNet(x_dim=x_dim, guidance_dim=guidance_dim)
        else:
            network = ResidualMLPScoreNet(
                x_dim=x_dim, guidance_dim=guidance_dim, hidden_dim=adm.hidden
            )
        return AsyncDiffusionDenoiser(
            whiten=whiten,
            network=network,
            schedule=NoiseSchedule(num_steps=adm.num_steps),
            in_key=in_key,
            guidance_keys=(keys.PREV_STATE_DENOISED, keys.PREV_ACTION),
            out_key=out_key,
            delta=delta,
            noise_std=noise_std,
            sampler=adm.sampler,
            num_sampling_steps=adm.sampling_steps,
            guidance_weight=adm.guidance_weight,
            project=project,
        )

    def _state_denoiser(self, obs_noise: torch.Tensor) -> AsyncDiffusionDenoiser | None:
        kind = self.parts.theta
        if kind is None:
            return None
        delta = self.settings["theta.delta"]  # 0 for no_obs_denoise: a generator only
        noise_std = None
        if delta == ESTIMATED:
            delta = 0  # the latent estimate replaces it at the first update
        elif not isinstance(delta, int):  # raw observations: the normalised known noise
            delta, noise_std = "auto", float(obs_noise.mean())
        latent = kind == "latent"
        # the encoder's head is a LayerNorm: clean latents lie on its output sphere
        project = nn.LayerNorm(self.state_dim, elementwise_affine=False) if latent else None
        return self._denoiser(
            x_dim=self.state_dim,
            in_key=keys.LATENT if latent else keys.OBSERVATION,
            out_key=keys.STATE_DENOISED,
            delta=delta,
            noise_std=noise_std,
            project=project,
            whiten=self.settings["theta.whiten"],
        )

    def _reward_denoiser(self, reward_noise: float) -> AsyncDiffusionDenoiser | None:
        """phi, with ``reward_noise`` the known reward std in normalised units."""
        if not self.parts.phi:
            return None
        delta = self.settings["phi.delta"]
        auto = not isinstance(delta, int)
        return self._denoiser(
            x_dim=1,
            in_key=keys.REWARD,
            out_key=keys.REWARD_DENOISED,
            delta="auto" if auto else delta,
            noise_std=reward_noise if auto else None,
        )

    def _adm_loss(self, denoiser) -> ADMLoss | None:
        if denoiser is None:
            return None
        adm = self.cfg.adm
        return ADMLoss(
            denoiser,
            asynchronous=self.parts.asynchronous,
            k0=adm.k0,
            low_step_fraction=adm.low_step_fraction,
            term_a_weight=adm.term_a_weight,
        )

    def _bisim_loss(self, encoder, theta, phi) -> LossModule | None:
        cfg, form = self.cfg, self.parts.bisim
        gamma = cfg.optim.gamma
        if form == "dbc":
            return DBCBisimulationLoss(
                encoder,
                GaussianTransitionModel(latent_dim=self.state_dim, action_dim=self.action_dim),
                nn.Linear(self.state_dim, 1),
                gamma=gamma,
            )
        if form == "paper":
            loss: BisimulationLoss | PairwiseBisimulationLoss = BisimulationLoss(
                state_weight=cfg.bisim.state_weight,
                reward_weight=cfg.bisim.reward_weight,
                reward=phi is not None,
            )
        elif form == "pairwise":
            loss = PairwiseBisimulationLoss(c_r=cfg.bisim.c_r, c_s=cfg.bisim.c_s, gamma=gamma)
        else:
            return None
        return DiffusionBisimulation(
            loss,
            theta,
            phi if form == "paper" else None,
            num_samples=cfg.bisim.num_samples,
            generation_steps=cfg.bisim.generation_steps,
            # term B alone trains the networks only above delta: samples stop there
            end_at_delta=cfg.adm.term_a_weight == 0,
        )

    # ------------------------------------------------------------------ parts by name
    @property
    def frontend(self) -> CaDiffFrontEnd:
        return self.loss.frontend

    @property
    def rl_loss(self) -> LossModule:
        return self.loss.rl_loss

    @property
    def encoder(self):
        return self.frontend.encoder

    @property
    def theta(self) -> AsyncDiffusionDenoiser | None:
        return self.frontend.theta

    @property
    def phi(self) -> AsyncDiffusionDenoiser | None:
        return self.frontend.phi

    @property
    def policy_key(self) -> str:
        return self.frontend.out_key

    def env_transforms(self) -> list[Transform]:
        """Fresh env transforms the policy reads (:meth:`CaDiffFrontEnd.env_transforms`)."""
        return self.frontend.env_transforms(self.action_dim)

    def policy(self) -> TensorDictSequential:
        """encoder ▸ theta ▸ actor (▸ TD3's exploration noise), one TensorDictSequential."""
        return self.frontend.policy(self.acting_actor)

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by the names used in the gradient table."""
        return {**rl_groups(self.rl_loss), **self.frontend.module_groups()}

    def _bisim_weight(self) -> float:
        """``bisim.weight`` (``"auto"``: 1 for the paper form, ``latent_dim`` for the pairwise
        form: its RMS-unit squared error times d is in Euclidean units)."""
        weight = self.cfg.bisim.weight
        if weight == "auto":
            weight = self.state_dim if self.parts.bisim == "pairwise" else 1.0
        return float(weight)

    def before_update(self, batch: TensorDictBase, updates: int) -> None:
        self.frontend.before_update(batch, updates)

    def after_update(self) -> None:
        self.frontend.after_update()
