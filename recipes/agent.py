"""The CaDiff agent and its baselines: modules, acting policy and the per-update losses.

docs/method.md §4. One module, ``causal_state`` = encoder ▸ theta (whichever exist), maps a history
window and the guidance ``(s_hat_{t-1}, a_{t-1})`` to ``s_tilde_t`` and ``s_hat_t``. It is
applied identically when acting and, in an update, to the batch root (guided by the stored
acting-time ``prev_state_denoised`` / ``prev_action`` written by
:class:`cadiff_torchrl.envs.carry.CarryForward`) and to ``"next"`` (guided by the
recomputed ``s_hat_t`` and ``a_t``):

    s_hat_t     = theta(zeta(o_t)     | stored s_hat_{t-1}, a_{t-1})
    s_hat_{t+1} = theta(zeta(o_{t+1}) | s_hat_t,            a_t)

so acting and updating apply the same rule, truncated one step back (docs/recipe.md).
An update then reads, top to bottom: causal states -> denoised reward -> ADM losses ->
bisimulation losses -> SAC losses -> diagnostics.
"""

from __future__ import annotations

import copy
import functools
from contextlib import nullcontext
from typing import cast

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import LossModule, SACLoss

from cadiff_torchrl import (
    ADMLoss,
    AsyncDiffusionDenoiser,
    BisimulationLoss,
    DBCBisimulationLoss,
    GaussianTransitionModel,
    LatentNoiseEstimator,
    NoiseSchedule,
    PairwiseBisimulationLoss,
    ResidualMLPScoreNet,
    UNet1DScoreNet,
    conditional_samples,
    frozen_parameters,
    keys,
    make_encoder,
)
from recipes.variants import Components, components, gradient_table


class Agent(nn.Module):
    """All trainable parts of one variant, built from the config and the env's sizes.

    Args:
        cfg: the recipe config.
        obs_dim: observation width seen by the agent (after masking).
        action_dim: action width.
        action_spec: the env's action spec (bounds of the tanh-normal policy).
        norm: the run's ``Normalisation`` (``delta="auto"`` needs the noise std in
            normalised units).
    """

    def __init__(self, cfg, *, obs_dim: int, action_dim: int, action_spec, norm) -> None:
        super().__init__()
        self.cfg = cfg
        self.parts: Components = components(cfg.variant, cfg.bisim.form)
        self.zeta_grad: str = cfg.zeta_grad
        self.table = gradient_table(cfg.zeta_grad)
        net = cfg.network
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.encoder: TensorDictModuleBase | None = None
        if self.parts.encoder:
            self.encoder = make_encoder(
                obs_dim, action_dim, hidden=net.encoder_hidden, latent_dim=net.latent_dim
            )
        self.state_dim = net.latent_dim if self.parts.encoder else obs_dim
        obs_noise = torch.as_tensor(cfg.env.obs_noise) / torch.tensor(norm.obs_scale)
        self.theta = self._make_state_denoiser(cfg, obs_noise)
        self.phi = self._make_reward_denoiser(cfg, norm)
        # theta's delta follows the latent noise the encoder passes through (docs/diffusion.md).
        self.noise_estimator: LatentNoiseEstimator | None = None
        if self.parts.theta == "latent" and self.parts.denoise_state and cfg.adm.delta == "auto":
            self.noise_estimator = LatentNoiseEstimator(
                latent_dim=self.state_dim,
                obs_noise_std=obs_noise.tolist(),
                momentum=cfg.adm.noise_momentum,
            )
        stages = [m for m in (self.encoder, self.theta) if m is not None]
        self.causal_state = TensorDictSequential(*stages) if stages else None
        self.policy_key = self._policy_key()
        self.actor = _make_actor(
            self.policy_key, self.state_dim, action_dim, action_spec, net.hidden
        )
        self.sac_loss = _make_sac_loss(
            cfg, self.actor, self.policy_key, self.state_dim, action_spec
        )
        if self.phi is not None:
            self.sac_loss.set_keys(reward=keys.REWARD_DENOISED)
        self.adm_state_loss = self._adm_loss(self.theta)
        self.adm_reward_loss = self._adm_loss(self.phi)
        self.bisim_loss = self._make_bisim_loss(cfg)
        self.encoder_target: TensorDictModuleBase | None = None
        if self.parts.bisim == "pairwise":
            assert self.encoder is not None
            self.encoder_target = copy.deepcopy(self.encoder).requires_grad_(False)

    # ------------------------------------------------------------------ builders
    def _policy_key(self) -> str:
        if self.theta is not None:
            return keys.STATE
        return keys.STATE_NOISY if self.parts.encoder else keys.OBSERVATION

    def _denoiser(
        self,
        cfg,
        *,
        x_dim: int,
        in_key,
        out_key,
        delta: int,
        project: nn.Module | None = None,
        whiten: bool = False,
    ) -> AsyncDiffusionDenoiser:
        adm = cfg.adm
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
            guidance_keys=(keys.PREV_STATE, keys.PREV_ACTION),
            out_key=out_key,
            delta=delta,
            sampler=adm.sampler,
            num_sampling_steps=adm.sampling_steps,
            guidance_weight=adm.guidance_weight,
            project=project,
        )

    def _make_state_denoiser(self, cfg, obs_noise: torch.Tensor) -> AsyncDiffusionDenoiser | None:
        kind = self.parts.theta
        if kind is None:
            return None
        delta = cfg.adm.delta
        if not self.parts.denoise_state:
            delta = 0  # a generator only (no_obs_denoise)
        elif delta == "auto" and kind == "raw":  # known: the normalised observation noise
            delta = NoiseSchedule(num_steps=cfg.adm.num_steps).delta_for_std(
                float(obs_noise.mean())
            )
        elif delta == "auto":
            delta = 0  # the latent estimate replaces it at the first update
        in_key = keys.STATE_NOISY if kind == "latent" else keys.OBSERVATION
        # the encoder's head is a LayerNorm: clean latents lie on its output sphere
        project = (
            nn.LayerNorm(self.state_dim, elementwise_affine=False) if kind == "latent" else None
        )
        return self._denoiser(
            cfg,
            x_dim=self.state_dim,
            in_key=in_key,
            out_key=keys.STATE,
            delta=delta,
            project=project,
            whiten=kind == "latent" and self.parts.denoise_state and cfg.adm.whiten,
        )

    def _make_reward_denoiser(self, cfg, norm) -> AsyncDiffusionDenoiser | None:
        if not self.parts.phi:
            return None
        delta = cfg.adm.reward_delta
        if delta == "auto":
            std = cfg.env.reward_noise / norm.reward_scale
            delta = NoiseSchedule(num_steps=cfg.adm.num_steps).delta_for_std(std)
        return self._denoiser(
            cfg, x_dim=1, in_key=keys.REWARD, out_key=keys.REWARD_DENOISED, delta=delta
        )

    def _adm_loss(self, denoiser) -> ADMLoss | None:
        if denoiser is None:
            return None
        return ADMLoss(
            denoiser,
            asynchronous=self.parts.asynchronous,
            k0=self.cfg.adm.k0,
            low_step_fraction=self.cfg.adm.low_step_fraction,
            term_a_weight=self.cfg.adm.term_a_weight,
        )

    def _make_bisim_loss(self, cfg) -> LossModule | None:
        gamma = cfg.optim.gamma
        if self.parts.bisim == "paper":
            return BisimulationLoss(
                c_r=cfg.bisim.c_r, c_s=cfg.bisim.c_s, reward=self.phi is not None, gamma=gamma
            )
        if self.parts.bisim == "pairwise":
            return PairwiseBisimulationLoss(c_r=cfg.bisim.c_r, c_s=cfg.bisim.c_s, gamma=gamma)
        if self.parts.bisim == "dbc":
            assert self.encoder is not None
            return DBCBisimulationLoss(
                self.encoder,
                GaussianTransitionModel(latent_dim=self.state_dim, action_dim=self.action_dim),
                nn.Linear(self.state_dim, 1),
                gamma=gamma,
            )
        return None

    def loss_weights(self, names) -> dict[str, float]:
        """Weight of each ``loss_*`` entry in the total (``bisim.weight`` on the bisimulation
        terms; ``"auto"``: 1 for the paper form, ``latent_dim`` for the pairwise form)."""
        weight = self.cfg.bisim.weight
        if weight == "auto":
            weight = self.state_dim if self.parts.bisim == "pairwise" else 1.0
        return {n: float(weight) if n.startswith("loss_bisim") else 1.0 for n in names}

    # ------------------------------------------------------------------ acting
    def policy(self) -> TensorDictSequential:
        """causal_state (encoder ▸ theta) ▸ actor, as one TensorDictSequential."""
        parts = [m for m in (self.causal_state, self.actor) if m is not None]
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
        if self.theta is not None:
            groups["theta"] = list(self.theta.network.parameters())
        if self.phi is not None:
            groups["phi"] = list(self.phi.network.parameters())
        if self.parts.bisim == "dbc":
            assert isinstance(self.bisim_loss, DBCBisimulationLoss)
            groups["dbc_transition"] = list(self.bisim_loss.transition_model.parameters())
            groups["dbc_reward"] = list(self.bisim_loss.reward_model.parameters())
        return groups

    # ------------------------------------------------------------------ around an update
    @torch.no_grad()
    def before_update(self, batch: TensorDictBase, updates: int) -> None:
        """Re-estimate theta's latent noise and delta every ``adm.noise_every`` updates."""
        if self.noise_estimator is None or updates % self.cfg.adm.noise_every:
            return
        assert self.encoder is not None and self.theta is not None
        std = self.noise_estimator.update(
            cast(nn.Module, self.encoder.module), batch.get(keys.HISTORY), obs_dim=self.obs_dim
        )
        if self.theta.whitened:
            w, w_inv, std = self.noise_estimator.whitening(self.cfg.adm.whiten_reg)
            self.theta.set_whitening(w, w_inv)
        sched = self.theta.schedule
        top = sched.noise_to_signal(sched.num_steps)
        self.theta.set_delta(sched.delta_for_std(min(std, top)))

    @torch.no_grad()
    def after_update(self) -> None:
        """Soft-update the pairwise form's target encoder."""
        if self.encoder_target is None:
            return
        assert self.encoder is not None
        target: list[torch.Tensor] = list(self.encoder_target.parameters())
        online = [p.detach() for p in self.encoder.parameters()]
        torch._foreach_lerp_(target, online, self.cfg.bisim.target_tau)

    # ------------------------------------------------------------------ update
    def losses(self, batch: TensorDictBase) -> TensorDict:
        """All ``loss_*`` entries of one update (each reaches only its ``self.table`` groups),
        plus detached diagnostics."""
        out: dict[str, torch.Tensor] = {}
        nxt, action = batch.get(keys.NEXT), batch.get(keys.ACTION)
        # 1. causal states: the acting module on the root (graph to zeta) and on "next"
        td_t = self._causal(batch)
        s_tilde_t = td_t.get(keys.STATE_NOISY) if self.encoder is not None else None
        s_hat_t = td_t.get(self.policy_key)
        next_in = nxt.select(*self._causal_in_keys())
        if self.theta is not None:
            next_in.set(keys.PREV_STATE, s_hat_t.detach())
            next_in.set(keys.PREV_ACTION, action)
        with torch.no_grad():
            td_next = self._causal(next_in)
        s_hat_next = td_next.get(self.policy_key)
        # 2. the critic's reward: phi(r_{t+1} | s_hat_t, a_t)
        reward = nxt.get(keys.REWARD)
        r_hat = reward
        if self.phi is not None:
            with torch.no_grad():
                r_hat = self.phi.denoise(reward, self._guidance(s_hat_t, action))
        # 3. ADM objectives on s_tilde_{t+1} and r_{t+1}, guided by (s_hat_t, a_t), detached
        guide = {keys.PREV_STATE: s_hat_t.detach(), keys.PREV_ACTION: action}
        if self.adm_state_loss is not None:
            x_next = td_next.get(self.adm_state_loss.tensor_keys.x)
            res = self.adm_state_loss(
                _td({self.adm_state_loss.tensor_keys.x: x_next, **guide}, batch.batch_size)
            )
            out["loss_adm_state"] = res.get("loss_adm")
            out["adm_low_step_mse_state"] = res.get("adm_low_step_mse")
        if self.adm_reward_loss is not None:
            res = self.adm_reward_loss(_td({keys.REWARD: reward, **guide}, batch.batch_size))
            out["loss_adm_reward"] = res.get("loss_adm")
            out["adm_low_step_mse_reward"] = res.get("adm_low_step_mse")
        # 4. bisimulation
        if self.bisim_loss is not None:
            assert s_tilde_t is not None
            zeta_t = s_tilde_t if self.zeta_grad != "critic" else s_tilde_t.detach()
            out.update(self._bisim(batch, td_next, s_hat_t.detach(), zeta_t, r_hat))
        # 5. SAC on s_hat (critic: graph to zeta unless zeta_grad=bisim; actor: detached)
        critic_state = s_hat_t if self.zeta_grad != "bisim" else s_hat_t.detach()
        sac_td = _td(
            {
                self.policy_key: critic_state,
                keys.ACTION: action,
                keys.NEXT: {
                    self.policy_key: s_hat_next,
                    self.sac_loss.tensor_keys.reward: r_hat,
                    keys.DONE: nxt.get(keys.DONE),
                    keys.TERMINATED: nxt.get(keys.TERMINATED),
                },
            },
            batch.batch_size,
        )
        out["loss_qvalue"], _ = self.sac_loss.qvalue_v2_loss(sac_td)
        actor_td = sac_td.clone(False).set(self.policy_key, s_hat_t.detach())
        out["loss_actor"], meta = self.sac_loss.actor_loss(actor_td)
        out["loss_alpha"] = self.sac_loss.alpha_loss(meta["log_prob"]).mean()
        # 6. diagnostics (detached)
        out["alpha"] = self.sac_loss.log_alpha.detach().exp()
        out["entropy"] = -meta["log_prob"].detach().mean()
        if s_tilde_t is not None:
            flat = s_tilde_t.detach().reshape(-1, s_tilde_t.shape[-1])
            out["encoded_std"] = flat.std(0).mean()  # collapse monitor
        out.update(self._denoising_diagnostics(td_t, reward, r_hat))
        return TensorDict(out, batch_size=[])

    def _causal_in_keys(self) -> list:
        if self.causal_state is None:
            return [keys.OBSERVATION]
        return list(self.causal_state.in_keys)

    def _causal(self, td: TensorDictBase) -> TensorDictBase:
        """encoder ▸ theta on ``td``'s inputs (theta's weights frozen: the critic shapes zeta
        through theta's chain, never theta itself); a new tensordict."""
        inputs = td.select(*self._causal_in_keys())
        if self.causal_state is None:
            return inputs
        frozen = frozen_parameters(self.theta.network) if self.theta is not None else nullcontext()
        with frozen:
            return self.causal_state(inputs)

    def _guidance(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([state.detach(), action.to(state.dtype)], dim=-1)

    def _noise(self, like: torch.Tensor, width: int) -> torch.Tensor:
        m = self.cfg.bisim.num_samples
        return torch.randn(*like.shape[:-1], m, width, device=like.device, dtype=like.dtype)

    def _bisim(self, batch, td_next, s_hat_t, zeta_t, r_hat) -> dict[str, torch.Tensor]:
        """The bisimulation loss entries and their diagnostics."""
        action, steps = batch.get(keys.ACTION), self.cfg.bisim.generation_steps
        assert self.bisim_loss is not None and self.encoder is not None
        if self.parts.bisim == "dbc":
            td = batch.select(*self.bisim_loss.in_keys)
            td.set(keys.STATE_NOISY, zeta_t)  # DBC reuses both encodings (not run again)
            td.set((keys.NEXT, keys.STATE_NOISY), td_next.get(keys.STATE_NOISY))
            frozen = (
                frozen_parameters(self.encoder) if self.zeta_grad == "critic" else nullcontext()
            )
            with frozen:
                res = self.bisim_loss(td)
            return {k: res.get(k) for k in self.parts.bisim_terms}
        assert self.theta is not None
        s_next = td_next.get(keys.STATE_NOISY)
        noise = self._noise(zeta_t, self.state_dim)
        if self.parts.bisim == "pairwise":
            assert self.encoder_target is not None
            with torch.no_grad():
                hist = batch.select(*self.encoder_target.in_keys)
                s_bar = self.encoder_target(hist).get(keys.STATE_NOISY)
                samples = conditional_samples(
                    self.theta,
                    s_bar,
                    action,
                    noise,
                    num_steps=steps,
                    end_step=self._end(self.theta),
                )
            entries = {keys.STATE_NOISY: zeta_t, keys.REWARD_DENOISED: r_hat, "next_state": samples}
            res = self.bisim_loss(_td(entries, batch.batch_size))
            diag = {k: res.get(k) for k in ("bisim_distance", "latent_distance")}
            return {
                "loss_bisim_pairwise": res.get("loss_bisim_pairwise"),
                **diag,
                **_sample_diagnostics(samples, s_next),
            }
        # the paper's form: the same noise for target and prediction (common random numbers)
        inputs = {}
        inputs["target_state"], inputs["predicted_state"] = _target_and_prediction(
            self.theta, s_hat_t, zeta_t, action, noise, steps, end_step=self._end(self.theta)
        )
        if self.phi is not None:
            reward = batch.get((keys.NEXT, keys.REWARD))
            clip = functools.partial(torch.clamp, min=float(reward.min()), max=float(reward.max()))
            inputs["target_reward"], inputs["predicted_reward"] = _target_and_prediction(
                self.phi,
                s_hat_t,
                zeta_t,
                action,
                self._noise(zeta_t, 1),
                steps,
                project=clip,
                end_step=self._end(self.phi),
            )
        res = self.bisim_loss(_td(inputs, batch.batch_size))
        return {**res.to_dict(), **_sample_diagnostics(inputs["target_state"], s_next)}

    def _end(self, denoiser: AsyncDiffusionDenoiser) -> int:
        """Where conditional samples stop: ``delta`` when term A is off (the network is then
        trained only above it), else 0."""
        return denoiser.delta if self.cfg.adm.term_a_weight == 0 else 0

    def _denoising_diagnostics(self, td_t, reward, r_hat) -> dict[str, torch.Tensor]:
        """How much theta and phi change their inputs, and the deltas in use."""
        out: dict[str, torch.Tensor] = {}
        if self.theta is not None:
            x = td_t.get(self.theta.in_keys[0]).detach()
            change = (td_t.get(keys.STATE).detach() - x).norm(dim=-1)
            out["denoise_state_rel"] = (change / x.norm(dim=-1).clamp_min(1e-8)).mean()
            out["delta_state"] = self.theta.delta_step.detach().float()
        if self.noise_estimator is not None:
            out["latent_noise_std"] = torch.tensor(self.noise_estimator.noise_std).nan_to_num()
            out["latent_noise_top3"] = torch.tensor(self.noise_estimator.top_share(3))
        if self.phi is not None:
            out["denoise_reward_abs"] = (r_hat - reward).abs().mean()
            out["delta_reward"] = self.phi.delta_step.detach().float()
        return out

    # ------------------------------------------------------------------ gradient diagnostics
    def zeta_gradients(self, losses: TensorDictBase, weights: dict[str, float]) -> dict[str, float]:
        """Norm of the gradient each (weighted) loss sends into zeta, and each one's cosine
        with the critic's (``grad_zeta/<loss>``, ``grad_zeta_cos/<loss>``). Keeps the graph."""
        if self.encoder is None:
            return {}
        params = [p for p in self.encoder.parameters() if p.requires_grad]
        grads: dict[str, torch.Tensor] = {}
        for name in [n for n in losses.keys() if n.startswith("loss_")]:  # noqa: SIM118
            if "encoder" not in self.table.get(name, frozenset()):
                continue
            g = torch.autograd.grad(
                losses.get(name) * weights.get(name, 1.0),
                params,
                retain_graph=True,
                allow_unused=True,
            )
            grads[name] = torch.cat(
                [
                    (gi if gi is not None else torch.zeros_like(p)).reshape(-1)
                    for gi, p in zip(g, params, strict=True)
                ]
            )
        out = {f"grad_zeta/{k}": float(v.norm()) for k, v in grads.items()}
        critic = grads.get("loss_qvalue")
        for name, flat in grads.items():
            if critic is not None and name != "loss_qvalue":
                denom = float(critic.norm() * flat.norm())
                out[f"grad_zeta_cos/{name}"] = float(critic @ flat) / denom if denom > 0 else 0.0
        return out


def _td(entries: dict, batch_size: torch.Size) -> TensorDict:
    return TensorDict(entries, batch_size=batch_size)


def _target_and_prediction(
    denoiser, target_state, zeta_t, action, noise, steps, project=None, end_step=0
):
    """Conditional samples guided by ``(s_hat_t, a)`` (detached target) and ``(zeta(o_t), a)``
    (the prediction, with its graph to zeta), in one batched sampler call per DDIM step."""
    n = target_state.shape[0]
    both = conditional_samples(
        denoiser,
        torch.cat([target_state.detach(), zeta_t]),
        torch.cat([action, action]),
        torch.cat([noise, noise]),
        num_steps=steps,
        project=project,
        end_step=end_step,
    )
    return both[:n].detach(), both[n:]


def _sample_diagnostics(samples: torch.Tensor, latents: torch.Tensor) -> dict[str, torch.Tensor]:
    """Do conditional samples ``(N, M, d)`` lie on the data? Norm and per-dim batch spread,
    each as a ratio to the observed next latents ``(N, d)``."""
    s = samples.detach()[..., 0, :].reshape(-1, samples.shape[-1])
    z = latents.detach().reshape(-1, latents.shape[-1])
    norm = s.norm(dim=-1).mean() / z.norm(dim=-1).mean().clamp_min(1e-8)
    spread = s.std(0).mean() / z.std(0).mean().clamp_min(1e-8)
    return {"sample_norm_ratio": norm, "sample_spread_ratio": spread}


def _make_sac_loss(cfg, actor, policy_key: str, state_dim: int, action_spec) -> SACLoss:
    action_dim = action_spec.shape[-1]
    qvalue = ValueOperator(
        MLP(
            in_features=state_dim + action_dim,
            num_cells=[cfg.network.hidden, cfg.network.hidden],
            out_features=1,
            activation_class=nn.ReLU,
        ),
        in_keys=[policy_key, keys.ACTION],
    )
    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_qvalue=True,
        alpha_init=1.0,
        target_entropy=cfg.optim.target_entropy,
        action_spec=action_spec,
    )
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    _ = loss.target_entropy  # registers its lazy buffer, so state_dicts match
    return loss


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
