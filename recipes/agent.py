"""The CaDiff agent and its baselines: modules, acting policy and the per-update losses.

SPEC §4. Acting: history -> zeta -> s_tilde_t -> theta(. | s_hat_{t-1}, a_{t-1}) -> s_hat_t
-> SAC actor. The recursion for s_hat inside an update uses the *stored* acting-time
guidance: ``prev_state_denoised`` (s_hat_{t-1}) and ``prev_action`` are written into each
transition by :class:`cadiff_torchrl.envs.carry.CarryForward`; the update recomputes

    s_hat_t     = theta(zeta(o_t)     | stored s_hat_{t-1}, a_{t-1})
    s_hat_{t+1} = theta(zeta(o_{t+1}) | s_hat_t,            a_t)

so acting and updating apply the same rule, truncated one step back (docs/recipe.md).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import SACLoss

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    BisimulationLoss,
    DBCBisimulationLoss,
    GaussianTransitionModel,
    NoiseSchedule,
    ResidualMLPScoreNet,
    UNet1DScoreNet,
    frozen_parameters,
    keys,
    make_encoder,
)
from recipes.variants import VARIANT_SPECS, VariantSpec


class Agent(nn.Module):
    """All trainable parts of one variant, built from the config and the env's sizes.

    Args:
        cfg: the recipe config.
        obs_dim: observation width seen by the agent (after masking).
        action_dim: action width.
        action_spec: the env's action spec (bounds of the tanh-normal policy).
        norm: the run's ``Normalisation`` (``adm.delta="auto"`` needs the noise std in
            normalised units).
    """

    def __init__(self, cfg, *, obs_dim: int, action_dim: int, action_spec, norm) -> None:
        super().__init__()
        self.norm = norm
        self.spec: VariantSpec = VARIANT_SPECS[cfg.variant]
        net = cfg.network
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.encoder: TensorDictModuleBase | None = None
        if self.spec.encoder:
            self.encoder = make_encoder(
                obs_dim, action_dim, hidden=net.encoder_hidden, latent_dim=net.latent_dim
            )
        self.state_dim = net.latent_dim if self.spec.encoder else obs_dim
        self.theta = self._make_state_denoiser(cfg)
        self.phi = self._make_reward_denoiser(cfg)
        self.policy_key = self._policy_key()
        self.actor = _make_actor(
            self.policy_key, self.state_dim, action_dim, action_spec, net.hidden
        )
        qvalue = ValueOperator(
            MLP(
                in_features=self.state_dim + action_dim,
                num_cells=[net.hidden, net.hidden],
                out_features=1,
                activation_class=nn.ReLU,
            ),
            in_keys=[self.policy_key, keys.ACTION],
        )
        self.sac_loss = SACLoss(
            actor_network=self.actor,
            qvalue_network=qvalue,
            num_qvalue_nets=2,
            loss_function="l2",
            delay_qvalue=True,
            alpha_init=1.0,
            target_entropy=cfg.optim.target_entropy,
            action_spec=action_spec,
        )
        self.sac_loss.make_value_estimator(gamma=cfg.optim.gamma)
        _ = self.sac_loss.target_entropy  # registers its lazy buffer, so state_dicts match
        if self.phi is not None:
            self.sac_loss.set_keys(reward=keys.REWARD_DENOISED)
        self.adm_state_loss = self._adm_loss(self.theta, self.spec.train_state_denoiser)
        self.adm_reward_loss = self._adm_loss(self.phi, self.spec.train_reward_denoiser)
        self.bisim_loss = self._make_bisim_loss(cfg)

    # ------------------------------------------------------------------ builders
    def _policy_key(self) -> str:
        if self.theta is not None:
            return keys.STATE
        return keys.STATE_NOISY if self.spec.encoder else keys.OBSERVATION

    def _denoiser(
        self, cfg, *, x_dim: int, in_key, out_key, train: bool, noise_std: float | None
    ) -> AsyncDiffusionDenoiser:
        adm = cfg.adm
        guidance_dim = self.state_dim + self.action_dim
        if adm.network == "unet":
            network: nn.Module = UNet1DScoreNet(x_dim=x_dim, guidance_dim=guidance_dim)
        else:
            network = ResidualMLPScoreNet(
                x_dim=x_dim, guidance_dim=guidance_dim, hidden_dim=adm.hidden
            )
        delta = adm.delta if train else 0
        if delta != "auto":
            noise_std = None
        return AsyncDiffusionDenoiser(
            network=network,
            schedule=NoiseSchedule(num_steps=adm.num_steps),
            in_key=in_key,
            guidance_keys=(keys.PREV_STATE, keys.PREV_ACTION),
            out_key=out_key,
            delta=delta,
            noise_std=noise_std,
            num_sampling_steps=adm.sampling_steps,
        )

    def _make_state_denoiser(self, cfg) -> AsyncDiffusionDenoiser | None:
        kind = self.spec.state_denoiser
        if kind is None:
            return None
        in_key = keys.STATE_NOISY if kind == "latent" else keys.OBSERVATION
        # "auto" needs the perturbation std in the denoised units: known for normalised
        # raw observations (mean over dims), unknown for a latent (config.validate refuses).
        scales = torch.tensor(self.norm.obs_scale)
        noise_std = float((cfg.env.obs_noise / scales).mean()) if kind == "raw" else None
        return self._denoiser(
            cfg,
            x_dim=self.state_dim,
            in_key=in_key,
            out_key=keys.STATE,
            train=self.spec.train_state_denoiser,
            noise_std=noise_std,
        )

    def _make_reward_denoiser(self, cfg) -> AsyncDiffusionDenoiser | None:
        if not self.spec.reward_denoiser:
            return None
        return self._denoiser(
            cfg,
            x_dim=1,
            in_key=keys.REWARD,
            out_key=keys.REWARD_DENOISED,
            train=self.spec.train_reward_denoiser,
            noise_std=cfg.env.reward_noise / self.norm.reward_scale,
        )

    def _adm_loss(self, denoiser, train: bool) -> ADMLoss | None:
        if denoiser is None or not train:
            return None
        return ADMLoss(denoiser, asynchronous=self.spec.asynchronous)

    def _cadiff_bisim_terms(self) -> tuple[str, ...]:
        """The CaDiff bisimulation terms that are not identically zero.

        The target is conditioned on s_hat_t, the prediction on zeta(o_t). With theta the
        identity (no_obs_denoise) s_hat_t == zeta(o_t) and both terms vanish; with phi the
        identity (no_reward_denoise) phi ignores its guidance and the reward term vanishes.
        """
        if self.spec.bisim != "cadiff" or not self.spec.train_state_denoiser:
            return ()
        if not self.spec.train_reward_denoiser:
            return ("loss_bisim_state",)
        return ("loss_bisim_state", "loss_bisim_reward")

    def _make_bisim_loss(self, cfg) -> nn.Module | None:
        if self._cadiff_bisim_terms():
            return BisimulationLoss(
                self.encoder,
                self.theta,
                self.phi,
                c_r=cfg.bisim.c_r,
                c_s=cfg.bisim.c_s,
                num_samples=cfg.bisim.num_samples,
            )
        if self.spec.bisim == "dbc":
            return DBCBisimulationLoss(
                self.encoder,
                GaussianTransitionModel(latent_dim=self.state_dim, action_dim=self.action_dim),
                nn.Linear(self.state_dim, 1),
                gamma=cfg.optim.gamma,
            )
        return None

    # ------------------------------------------------------------------ acting
    def policy(self) -> TensorDictSequential:
        """encoder -> theta -> actor (whichever exist) as one TensorDictSequential."""
        parts = [m for m in (self.encoder, self.theta, self.actor) if m is not None]
        return TensorDictSequential(*parts)

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by the names used in the gradient table."""
        groups: dict[str, list[nn.Parameter]] = {
            "actor": list(self.sac_loss.actor_network_params.values(True, True)),
            "qvalue": list(self.sac_loss.qvalue_network_params.values(True, True)),
            "alpha": [self.sac_loss.log_alpha],
        }
        if self.encoder is not None:
            groups["encoder"] = list(self.encoder.parameters())
        # An identity denoiser (no_obs_denoise / no_reward_denoise) has nothing to train.
        if self.theta is not None and self.spec.train_state_denoiser:
            groups["theta"] = list(self.theta.network.parameters())
        if self.phi is not None and self.spec.train_reward_denoiser:
            groups["phi"] = list(self.phi.network.parameters())
        if self.spec.bisim == "dbc":
            groups["dbc_transition"] = list(self.bisim_loss.transition_model.parameters())
            groups["dbc_reward"] = list(self.bisim_loss.reward_model.parameters())
        return groups

    # ------------------------------------------------------------------ update
    def losses(self, batch: TensorDictBase) -> TensorDict:
        """All ``loss_*`` entries of one update (each reaches only its GRADIENT_TABLE modules),
        plus detached diagnostics (``encoded_std``)."""
        out: dict[str, torch.Tensor] = {}
        sac_td = self._sac_inputs(batch, out)
        loss_q, _ = self.sac_loss.qvalue_v2_loss(sac_td)
        actor_td = sac_td.clone(False)
        actor_td.set(self.policy_key, sac_td.get(self.policy_key).detach())
        loss_actor, meta = self.sac_loss.actor_loss(actor_td)
        out["loss_qvalue"] = loss_q
        out["loss_actor"] = loss_actor
        out["loss_alpha"] = self.sac_loss.alpha_loss(meta["log_prob"]).mean()
        return TensorDict(out, batch_size=[])

    def _encode(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """s_tilde_t (with grad, for the critic) and s_tilde_{t+1} (a target: no grad)."""
        assert self.encoder is not None
        td_t = self.encoder(batch.select(*self.encoder.in_keys))
        with torch.no_grad():
            td_next = self.encoder(batch.get(keys.NEXT).select(*self.encoder.in_keys))
        return td_t.get(keys.STATE_NOISY), td_next.get(keys.STATE_NOISY)

    def _guided(
        self, denoiser, x: torch.Tensor, prev_state: torch.Tensor, prev_action: torch.Tensor
    ) -> TensorDict:
        td = TensorDict(
            {denoiser.in_keys[0]: x, keys.PREV_STATE: prev_state, keys.PREV_ACTION: prev_action},
            batch_size=x.shape[:-1],
        )
        return td

    def _sac_inputs(self, batch: TensorDictBase, out: dict[str, torch.Tensor]) -> TensorDict:
        """The (state, action, next state, reward) tensordict SACLoss reads, per variant.

        With the CaDiff bisimulation loss, the critic's s_hat_{t+1} and denoised reward are
        the loss's target means: the same denoiser calls, made once (docs/recipe.md).
        """
        nxt = batch.get(keys.NEXT)
        action = batch.get(keys.ACTION)
        if self.encoder is not None:
            s_t, s_next = self._encode(batch)
            # Collapse monitor (docs/bisimulation.md): mean per-dimension spread over the batch.
            out["encoded_std"] = s_t.detach().reshape(-1, s_t.shape[-1]).std(0).mean()
        else:
            s_t, s_next = batch.get(keys.OBSERVATION), nxt.get(keys.OBSERVATION)
        reward = nxt.get(keys.REWARD)
        s_hat_t, guidance_next, guidance_reward = s_t, None, None
        if self.theta is not None:
            with frozen_parameters(self.theta.network):
                td_t = self._guided(
                    self.theta, s_t, batch.get(keys.PREV_STATE), batch.get(keys.PREV_ACTION)
                )
                s_hat_t = self.theta(td_t).get(keys.STATE)
            guidance_next = self._guided(self.theta, s_next.detach(), s_hat_t.detach(), action)
            if self.adm_state_loss is not None:
                out["loss_adm_state"] = self.adm_state_loss(guidance_next).get("loss_adm")
        if self.phi is not None:
            guidance_reward = self._guided(self.phi, reward, s_hat_t.detach(), action)
            if self.adm_reward_loss is not None:
                out["loss_adm_reward"] = self.adm_reward_loss(guidance_reward).get("loss_adm")
        targets = {}
        if self.bisim_loss is not None:
            targets = self._bisim(batch, s_hat_t, s_t, s_next, out)
        s_hat_next = targets.get("target_state")
        if s_hat_next is None:
            s_hat_next = s_next
            if guidance_next is not None:
                s_hat_next = self._denoised(self.theta, guidance_next)
        reward_key = keys.REWARD
        if guidance_reward is not None:
            reward_key = keys.REWARD_DENOISED
            reward = targets.get("target_reward")
            if reward is None:
                reward = self._denoised(self.phi, guidance_reward)
        return TensorDict(
            {
                self.policy_key: s_hat_t,
                keys.ACTION: action,
                keys.NEXT: {
                    self.policy_key: s_hat_next.detach(),
                    reward_key: reward,
                    keys.DONE: nxt.get(keys.DONE),
                    keys.TERMINATED: nxt.get(keys.TERMINATED),
                },
            },
            batch_size=batch.batch_size,
        )

    @staticmethod
    @torch.no_grad()
    def _denoised(denoiser, guided: TensorDict) -> torch.Tensor:
        return denoiser(guided.clone(False)).get(denoiser.out_keys[0])

    def _bisim(self, batch, s_hat_t, s_t, s_next, out) -> dict[str, torch.Tensor]:
        """Write the bisimulation losses into ``out``; return the CaDiff target means."""
        assert self.encoder is not None
        td = batch.select(*self.encoder.in_keys, keys.ACTION)
        td.set((keys.NEXT, keys.REWARD), batch.get((keys.NEXT, keys.REWARD)))
        if self.spec.bisim == "cadiff":
            td.set(keys.STATE, s_hat_t.detach())
            td.set(keys.STATE_NOISY, s_t)  # zeta(o_t) with its graph: not encoded twice
            td.set((keys.NEXT, keys.STATE_NOISY), s_next.detach())
            res = self.bisim_loss(td)
            out.update({k: res.get(k) for k in self._cadiff_bisim_terms()})
            return {k: res.get(k) for k in ("target_state", "target_reward")}
        td.set(keys.STATE_NOISY, s_t)  # DBC reuses both encodings (not run again)
        td.set((keys.NEXT, keys.STATE_NOISY), s_next.detach())
        res = self.bisim_loss(td)
        out.update({k: res.get(k) for k in ("loss_bisim", "loss_transition", "loss_reward")})
        return {}


def _make_actor(
    in_key: str, state_dim: int, action_dim: int, action_spec, hidden: int
) -> ProbabilisticActor:
    net = nn.Sequential(
        MLP(
            in_features=state_dim,
            num_cells=[hidden, hidden],
            out_features=2 * action_dim,
            activation_class=nn.ReLU,
        ),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1),
    )
    module = TensorDictModule(net, in_keys=[in_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module=module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )
