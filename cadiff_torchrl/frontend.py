"""The CaDiff front-end: encoder ▸ theta (▸ phi) with their auxiliary losses, in front of any
TorchRL off-policy loss (docs/method.md §4).

Acting runs encoder ▸ theta ▸ actor (``cadiff_torchrl/acting.py``). An update applies the
same zeta and theta to the batch root (guided by the guidance stored at acting time) and to
``"next"`` (guided by what follows from step t)::

    s_hat_t     = theta(zeta(o_t)     | stored s_hat_{t-1}, a_{t-1})
    s_hat_{t+1} = theta(zeta(o_{t+1}) | s_hat_t,            a_t)

or, with theta on the observation before a recurrent zeta, ``zeta(theta(o_t | guidance))``.
The encoder decides what a replay batch is: transitions, or a recurrent encoder's blocks.

:meth:`CaDiffFrontEnd.forward` turns a replay batch into (1) the batch a TorchRL loss reads
through its normal keys (:attr:`CaDiffFrontEnd.out_key`, the denoised reward) and (2) the
ADM and bisimulation losses with their diagnostics, top to bottom: causal states ->
denoised reward -> ADM losses -> bisimulation losses -> the RL loss's batch -> diagnostics."""

from __future__ import annotations

import copy
from contextlib import nullcontext
from typing import cast

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int, check_number, checked_once, frozen_parameters
from cadiff_torchrl.acting import acting_policy, acting_transforms, theta_guidance
from cadiff_torchrl.envs.previous_window import next_window
from cadiff_torchrl.metrics.denoising import denoising_diagnostics
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.encoder import Encoder
from cadiff_torchrl.modules.kalman import KalmanStep
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator
from cadiff_torchrl.objectives.adm import ADMLoss
from cadiff_torchrl.spec import BISIM_LOSSES, gradient_table

__all__ = ["CaDiffFrontEnd"]


class CaDiffFrontEnd(nn.Module):
    """Encoder ▸ theta (▸ phi) and their ADM / bisimulation losses.

    Args:
        encoder: ``zeta``, an :class:`~cadiff_torchrl.modules.encoder.Encoder`
            (:func:`~cadiff_torchrl.modules.recurrent_encoder.make_recurrent_encoder` or
            :func:`~cadiff_torchrl.modules.encoder.make_encoder`; writes ``keys.LATENT``), or
            None: the policy reads the observation.
        theta: the state denoiser (writes ``keys.STATE_DENOISED``), or None. On the latent
            (reads ``keys.LATENT``) it runs after zeta; on the observation with an encoder,
            before it (the encoder then reads ``keys.STATE_DENOISED``).
        phi: the reward denoiser (writes ``keys.REWARD_DENOISED``), or None.
        adm_state_loss: the ADM objective of ``theta`` (None: theta is not trained).
        adm_reward_loss: the ADM objective of ``phi``.
        bisim_loss: a bisimulation loss on the update's states (``parameter_groups()`` names
            its own parameters): :class:`~cadiff_torchrl.objectives.diffusion_bisimulation.
            DiffusionBisimulation` or :class:`~cadiff_torchrl.objectives.dbc.
            DBCBisimulationLoss`; None for none.
        noise_estimator: re-estimates theta's ``delta`` from the latent noise (None: fixed).
        zeta_grad: what trains zeta (:data:`~cadiff_torchrl.spec.ZETA_GRAD`): its
            :func:`~cadiff_torchrl.spec.gradient_table` sets the detaches.
        theta_trains_zeta: theta's loss reaches zeta through its guidance (theta before zeta
            guided by zeta's previous latent; the table's ``loss_adm_state`` row).
        noise_every: updates between two latent-noise estimates.
        whiten_reg: ridge of the whitening from the noise estimate.
        target_tau: soft-update rate of the pairwise form's target encoder.
        state_on_path: the RL loss (or a theta-first zeta) reads theta's ``s_hat`` (True),
            else its input (theta still trains and serves the bisimulation).
        reward_on_path: the critic's TD target reads phi's ``r_hat`` (True) or the observed
            reward (False: phi still trains and serves the bisimulation).
        estimate_delta: with ``noise_estimator``, set theta's delta from the latent-noise
            estimate (False: theta keeps its delta; the estimate serves the whitening only).
        actor_encoder: the actor's own encoder (its latent under another key), trained by
            the actor loss alone, while ``encoder`` serves the critic; only for a recurrent
            baseline (no theta, no bisimulation). The actor then reads :attr:`actor_key`.

    Raises:
        ValueError: on an unknown ``zeta_grad``, a bisimulation loss without an encoder,
            CaDiff's bisimulation without theta, or an ``actor_encoder`` beside theta, a
            bisimulation loss or no critic encoder.
    """

    def __init__(
        self,
        *,
        encoder: Encoder | None = None,
        theta: AsyncDiffusionDenoiser | KalmanStep | None = None,
        phi: AsyncDiffusionDenoiser | None = None,
        adm_state_loss: ADMLoss | None = None,
        adm_reward_loss: ADMLoss | None = None,
        bisim_loss: LossModule | None = None,
        noise_estimator: LatentNoiseEstimator | None = None,
        zeta_grad: str = "both",
        theta_trains_zeta: bool = False,
        noise_every: int = 10,
        whiten_reg: float = 0.1,
        target_tau: float = 0.005,
        state_on_path: bool = True,
        reward_on_path: bool = True,
        estimate_delta: bool = True,
        actor_encoder: Encoder | None = None,
    ) -> None:
        super().__init__()
        #: loss -> the groups it trains; the detaches below are read from it
        self.table = gradient_table(zeta_grad, theta_trains_zeta=theta_trains_zeta)
        bisim_rows = {"encoder" in self.table[n] for n in BISIM_LOSSES}
        if len(bisim_rows) != 1:  # they share one zeta_t: all reach zeta or none does
            raise ValueError(f"gradient table: the bisimulation rows disagree on zeta {self.table}")
        self.critic_trains_zeta = "encoder" in self.table["loss_qvalue"]
        self.bisim_trains_zeta = bisim_rows.pop()
        check_int("noise_every", noise_every)
        check_number("target_tau", target_tau, gt=0, le=1)
        check_number("whiten_reg", whiten_reg, gt=0)
        if bisim_loss is not None and encoder is None:
            raise ValueError("bisim_loss needs an encoder (it shapes zeta), got encoder=None")
        if actor_encoder is not None and not (encoder is not None and theta is bisim_loss is None):
            raise ValueError("actor_encoder needs an encoder, and neither theta nor a bisim_loss")
        self.encoder, self.theta, self.phi, self.actor_encoder = encoder, theta, phi, actor_encoder
        #: theta denoises the observation before zeta reads it (zeta reads theta's output)
        on_obs = theta is not None and theta.in_keys[0] == keys.OBSERVATION
        self.theta_first = on_obs and encoder is not None
        if self.theta_first and cast(Encoder, encoder).in_keys[0] != keys.STATE_DENOISED:
            raise ValueError("theta on the observation before zeta: zeta must read its output")
        self.theta_guidance = theta_guidance(theta, self.theta_first)  # what guides theta
        #: theta's loss reaches zeta (through the latent that guides it)
        self.theta_trains_zeta = theta is not None and "encoder" in self.table["loss_adm_state"]
        if theta_trains_zeta and self.theta_guidance != "latent":
            raise ValueError("theta_trains_zeta: theta must be guided by zeta's latent")
        self.adm_state_loss, self.adm_reward_loss = adm_state_loss, adm_reward_loss
        self.bisim_loss, self.noise_estimator = bisim_loss, noise_estimator
        self.noise_every, self.whiten_reg, self.target_tau = noise_every, whiten_reg, target_tau
        self.state_on_path, self.reward_on_path = bool(state_on_path), bool(reward_on_path)
        self.estimate_delta = bool(estimate_delta)
        self.encoder_target: Encoder | None = None
        if bisim_loss is not None and bisim_loss.needs_target_encoder:
            target = copy.deepcopy(cast(nn.Module, encoder)).requires_grad_(False)
            self.encoder_target = cast(Encoder, target)  # a frozen copy: no gradient reaches it

    @property
    def out_key(self) -> str:
        """The entry the RL loss's actor and critic read: ``s_hat`` with theta on the path
        after zeta (or without one), else ``s_tilde`` with an encoder, else the observation."""
        if self.theta is not None and self.state_on_path and not self.theta_first:
            return keys.STATE_DENOISED
        return keys.LATENT if self.encoder is not None else keys.OBSERVATION

    @property
    def actor_key(self) -> str:
        """The entry the actor reads: the actor encoder's latent, else :attr:`out_key`."""
        encoder = self.actor_encoder
        return encoder.out_keys[0] if encoder is not None else self.out_key

    def encoders(self) -> list[Encoder]:
        """zeta and the actor's own encoder, whichever exist."""
        return [e for e in (self.encoder, self.actor_encoder) if e is not None]

    def policy(self, actor: TensorDictModuleBase) -> TensorDictSequential:
        """What acting runs (:func:`~cadiff_torchrl.acting.acting_policy`)."""
        return acting_policy(self, actor)

    def env_transforms(self, action_dim: int) -> list[Transform]:
        """What acting needs in the env (:func:`~cadiff_torchrl.acting.acting_transforms`)."""
        return acting_transforms(self, action_dim)

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by the names of the gradient table (docs/method.md §4)."""
        modules = {"encoder": self.encoder, "actor_encoder": self.actor_encoder,
                   "theta": getattr(self.theta, "network", None),
                   "phi": getattr(self.phi, "network", None)}  # fmt: skip
        groups = {name: list(m.parameters()) for name, m in modules.items() if m is not None}
        if self.bisim_loss is not None:
            groups.update(self.bisim_loss.parameter_groups())
        return groups

    # ------------------------------------------------------------------ around an update
    @torch.no_grad()
    def calibrate(self, data: TensorDictBase) -> dict[str, float]:
        """The Kalman step's gain from newly collected steps ``data`` (transitions with their
        acting-time guidance), before an update trains on them; what to log."""
        if not isinstance(self.theta, KalmanStep):
            return {}
        x, guidance = self.theta.read_inputs(self._state_inputs(data, None, guidance=True))
        return {"kalman_gain": float(self.theta.calibrate(x, guidance).mean())}

    def before_update(self, batch: TensorDictBase, updates: int) -> None:
        """Re-estimate theta's latent noise and delta every ``noise_every`` updates."""
        if self.noise_estimator is None or updates % self.noise_every:
            return
        assert self.encoder is not None
        theta = cast(AsyncDiffusionDenoiser, self.theta)  # a latent theta: a diffusion one
        std = self.encoder.estimate_noise(batch, self.noise_estimator)
        if theta.whitened:
            w, w_inv, std = self.noise_estimator.whitening(self.whiten_reg)
            theta.set_whitening(w, w_inv)
        if self.estimate_delta:
            sched = theta.schedule
            theta.set_delta(sched.delta_for_std(min(std, sched.noise_to_signal(sched.num_steps))))

    @torch.no_grad()
    def after_update(self) -> None:
        """Soft-update the pairwise form's target encoder."""
        if self.encoder_target is None:
            return
        assert self.encoder is not None
        target: list[torch.Tensor] = list(self.encoder_target.parameters())
        online = [p.detach() for p in self.encoder.parameters()]
        torch._foreach_lerp_(target, online, self.target_tau)

    # ------------------------------------------------------------------ update
    def forward(self, batch: TensorDictBase) -> tuple[TensorDict, TensorDict]:
        """``(rl_batch, aux)`` of one replay batch (not modified).

        ``rl_batch``: the state at the root (its graph to zeta unless ``zeta_grad="bisim"``)
        and under ``"next"`` (no graph), the action, the (denoised) reward, done and
        terminated, under the keys a TorchRL loss reads by default. ``aux``: the
        ``loss_adm_*`` and ``loss_bisim*`` entries (each reaching only its gradient-table
        groups) and detached diagnostics.
        """
        leaves = [cast(torch.Tensor, t) for t in batch.values(True, True)]
        with checked_once("replay batch", leaves):  # one finiteness check per update
            return self._forward(batch)

    def _forward(self, batch: TensorDictBase) -> tuple[TensorDict, TensorDict]:
        out: dict[str, torch.Tensor] = {}
        # 1. causal states: zeta on o_t (graph) and o_{t+1}, then theta (graph to zeta); or,
        # with theta first, theta on o_t and o_{t+1} (no graph), then zeta on its outputs
        blocks = self.denoised_observations(batch) if self.theta_first else batch
        batch, td_t, s_tilde_next = self.causal_states(blocks)
        s_tilde_t = td_t.get(keys.LATENT) if self.encoder is not None else None
        nxt, action = batch.get(keys.NEXT), batch.get(keys.ACTION)
        rl_state = td_t.get(self.out_key)
        theta_on_state = self.theta is not None and not self.theta_first  # theta after zeta
        s_hat_t = td_t.get(keys.STATE_DENOISED) if theta_on_state else rl_state
        td_next = self._state_inputs(nxt, s_tilde_next, guidance=False)
        if theta_on_state:
            with torch.no_grad():
                td_next = self._denoise_state(td_next.update(self._next_guidance(batch, s_hat_t)))
        # 2. the critic's reward: phi(r_{t+1} | s_hat_t, a_t)
        reward = nxt.get(keys.REWARD)
        r_hat = reward
        if self.phi is not None:
            with torch.no_grad():
                guidance = torch.cat([s_hat_t.detach(), action.to(s_hat_t.dtype)], dim=-1)
                r_hat = self.phi.denoise(reward, guidance)
        # 3. ADM objectives on s_tilde_{t+1} (or o_{t+1}) and r_{t+1}, guided by step t
        guide = {keys.PREV_STATE_DENOISED: s_hat_t.detach(), keys.PREV_ACTION: action}
        if self.adm_state_loss is not None:
            x_key = cast(KalmanStep | AsyncDiffusionDenoiser, self.theta).in_keys[0]
            x_next = (nxt if self.theta_first else td_next).get(x_key)
            theta_t = batch.get(keys.STATE_DENOISED) if self.theta_first else s_hat_t
            zeta_t = s_tilde_t  # the update's zeta_t: its graph to zeta where the table says
            if zeta_t is not None and not self.theta_trains_zeta:
                zeta_t = zeta_t.detach()
            theta_guide = self._next_guidance(batch, theta_t, zeta_t)
            res = self.adm_state_loss(_td({x_key: x_next, **theta_guide}, batch))
            out["loss_adm_state"] = res.get("loss_adm")
            if "adm_low_step_mse" in res:  # a diffusion theta's (not the Kalman step's)
                out["adm_low_step_mse_state"] = res.get("adm_low_step_mse")
        if self.adm_reward_loss is not None:
            res = self.adm_reward_loss(_td({keys.REWARD: reward, **guide}, batch))
            out["loss_adm_reward"] = res.get("loss_adm")
            out["adm_low_step_mse_reward"] = res.get("adm_low_step_mse")
        # 4. bisimulation
        if self.bisim_loss is not None:
            assert s_tilde_t is not None
            zeta_t = s_tilde_t if self.bisim_trains_zeta else s_tilde_t.detach()
            s_bar = None  # the pairwise form's target encoding of o_t
            if self.encoder_target is not None:
                with torch.no_grad():
                    s_bar = self.encode(blocks, self.encoder_target, with_next=False)[1]
            states = {
                keys.LATENT: zeta_t,
                keys.STATE_DENOISED: s_hat_t.detach(),
                keys.ACTION: action,
                keys.REWARD_DENOISED: r_hat,
                keys.NEXT: {keys.LATENT: td_next.get(keys.LATENT), keys.REWARD: reward},
            }
            if s_bar is not None:
                states[keys.LATENT_TARGET] = s_bar
            # a table without zeta in the bisimulation rows: it reaches no encoder parameter
            # (DBC runs its own models on zeta's outputs; CaDiff's forms read the detached zeta_t)
            encoder = cast(nn.Module, self.encoder)
            frozen = nullcontext() if self.bisim_trains_zeta else frozen_parameters(encoder)
            with frozen:
                out.update(self.bisim_loss(_td(states, batch)).to_dict())
        # 5. what the RL loss reads (the critic's graph to zeta where its table row says so)
        if not self.critic_trains_zeta:
            rl_state = rl_state.detach()
        next_entries = {
            self.out_key: td_next.get(self.out_key),
            keys.REWARD: r_hat if self.reward_on_path else reward,
            keys.DONE: nxt.get(keys.DONE),
            keys.TERMINATED: nxt.get(keys.TERMINATED),
        }
        rl_entries = {self.out_key: rl_state, keys.ACTION: action, keys.NEXT: next_entries}
        if self.actor_encoder is not None:  # the actor's latents: its graph at t only
            _, actor_t, actor_next = self.actor_encoder.replay(blocks)
            rl_entries[self.actor_key], next_entries[self.actor_key] = actor_t, actor_next
        rl_batch = _td(rl_entries, batch)
        # 6. diagnostics (detached)
        if s_tilde_t is not None:
            flat = s_tilde_t.detach().reshape(-1, s_tilde_t.shape[-1])
            out["encoded_std"] = flat.std(0).mean()  # collapse monitor
        theta_io = batch if self.theta_first else td_t  # theta's input and output
        out.update(denoising_diagnostics(self, theta_io, reward, r_hat))
        return rl_batch, TensorDict(out, batch_size=[])

    def causal_states(
        self, batch: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase, torch.Tensor | None]:
        """The update's causal states at the root: ``(transitions, td_t, s_tilde_{t+1})``.

        ``transitions`` are the batch's trained rows (a recurrent encoder's blocks without
        their burn-in, flattened); ``td_t`` holds ``s_tilde_t`` (graph to zeta) and, with
        theta, ``s_hat_t`` guided by the stored acting-time ``(s_hat_{t-1}, a_{t-1})``: the
        function acting applied (docs/method.md §4).
        """
        batch, s_tilde_t, s_tilde_next = self.encode(batch)
        if self.theta_first:  # theta ran before zeta (denoised_observations)
            return batch, self._state_inputs(batch, s_tilde_t, guidance=False), s_tilde_next
        # theta off the path: its s_hat_t carries no graph (nothing differentiates through it)
        graph = torch.no_grad() if not self.state_on_path else nullcontext()
        with graph:
            td_t = self._denoise_state(self._state_inputs(batch, s_tilde_t, guidance=True))
        return batch, td_t, s_tilde_next

    def encode(
        self, batch: TensorDictBase, encoder: Encoder | None = None, with_next: bool = True
    ) -> tuple[TensorDictBase, torch.Tensor | None, torch.Tensor | None]:
        """``(transitions, s_tilde_t, s_tilde_{t+1})``: zeta on ``o_t`` (graph to zeta) and
        ``o_{t+1}`` (no graph; None unless ``with_next``), by the encoder's own replay
        (:meth:`~cadiff_torchrl.modules.encoder.Encoder.replay`); ``encoder`` defaults to zeta.
        """
        encoder = self.encoder if encoder is None else encoder
        if encoder is None:
            return batch, None, None
        return encoder.replay(batch, with_next)

    @torch.no_grad()
    def denoised_observations(self, batch: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``batch`` with theta's ``s_hat`` of ``o_t`` (guided by the
        stored acting-time guidance) and of ``o_{t+1}`` (guided by what follows from step
        ``t``), what a theta-first zeta reads; the observation itself when theta is off the
        path."""
        obs, nxt = batch.get(keys.OBSERVATION), batch.get(keys.NEXT)
        s_hat, s_hat_next = obs, nxt.get(keys.OBSERVATION)
        if self.state_on_path:
            td = self._denoise_state(self._state_inputs(batch, None, guidance=True))
            s_hat = td.get(keys.STATE_DENOISED)
            td = self._state_inputs(nxt, None, guidance=False).update(
                self._next_guidance(batch, s_hat)
            )
            s_hat_next = self._denoise_state(td).get(keys.STATE_DENOISED)
        out = batch.clone(False).set(keys.STATE_DENOISED, s_hat)
        return out.set((keys.NEXT, keys.STATE_DENOISED), s_hat_next)

    def _next_guidance(
        self, batch: TensorDictBase, s_hat_t: torch.Tensor, latent: torch.Tensor | None = None
    ) -> dict:
        """theta's guidance at ``t + 1`` from step ``t`` of ``batch``: the window moved on by
        ``(o_t, a_t)``, zeta's ``latent`` of step t (default: as acting stored it) with
        ``a_t``, or the carried ``(s_hat_t, a_t)``."""
        action = batch.get(keys.ACTION)
        if self.theta_guidance == "window":
            window = batch.get(keys.PREV_WINDOW)
            return {keys.PREV_WINDOW: next_window(window, batch.get(keys.OBSERVATION), action)}
        if self.theta_guidance == "latent":
            z_t = batch.get((keys.NEXT, keys.PREV_LATENT)) if latent is None else latent
            return {keys.PREV_LATENT: z_t.to(action.dtype), keys.PREV_ACTION: action}
        return {keys.PREV_STATE_DENOISED: s_hat_t.detach(), keys.PREV_ACTION: action}

    def _state_inputs(
        self, td: TensorDictBase, latent: torch.Tensor | None, *, guidance: bool
    ) -> TensorDict:
        """theta's input (or the RL state without theta) at the root or ``"next"`` of the
        transitions ``td``: the latent (else the observation), and with ``guidance`` the
        stored ADM guidance."""
        state = latent if latent is not None else td.get(keys.OBSERVATION)
        entries = {keys.LATENT if latent is not None else keys.OBSERVATION: state}
        if guidance and self.theta is not None:  # stored guidance may be in half precision
            entries.update({k: td.get(k).to(state.dtype) for k in self.theta.in_keys[1:]})
        return _td(entries, td)

    def _denoise_state(self, inputs: TensorDict) -> TensorDictBase:
        """theta on ``inputs`` (its weights frozen: the critic shapes zeta through theta's
        chain, never theta itself)."""
        if self.theta is None:
            return inputs
        with frozen_parameters(self.theta.network):
            return self.theta(inputs)


def _td(entries: dict, like: TensorDictBase) -> TensorDict:
    return TensorDict(entries, batch_size=like.batch_size)
