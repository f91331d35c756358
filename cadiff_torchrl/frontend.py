"""The CaDiff front-end: encoder ▸ theta (▸ phi) with their auxiliary losses, in front of any
TorchRL off-policy loss (docs/method.md §4).

Acting runs encoder ▸ theta ▸ actor (:meth:`CaDiffFrontEnd.policy`): zeta maps the
observation history (a recurrent encoder's carried state, or a window) to ``s_tilde_t`` and
theta denoises it guided by ``(s_hat_{t-1}, a_{t-1})``. An update applies the same zeta and
theta to the batch root (guided by the stored acting-time ``prev_state_denoised`` /
``prev_action`` written by :class:`~cadiff_torchrl.envs.carry.CarryForward`) and to
``"next"`` (guided by the recomputed ``s_hat_t`` and ``a_t``):

    s_hat_t     = theta(zeta(o_t)     | stored s_hat_{t-1}, a_{t-1})
    s_hat_{t+1} = theta(zeta(o_{t+1}) | s_hat_t,            a_t)

With a recurrent encoder the batch is ``(N, T)`` blocks of consecutive steps
(:class:`~cadiff_torchrl.replay.BlockSampler`); the transitions are their rows after
``burn_in`` (docs/encoder.md).

:meth:`CaDiffFrontEnd.forward` turns a replay batch into (1) the batch a TorchRL loss
(``SACLoss``, ``TD3Loss``, ``CrossQLoss``, ...) reads through its normal keys: the state
under :attr:`CaDiffFrontEnd.out_key` at the root and under ``"next"``, the denoised reward
under ``("next", "reward")``; and (2) the ADM and bisimulation losses with their
diagnostics. It reads, top to bottom: causal states -> denoised reward -> ADM losses ->
bisimulation losses -> the RL loss's batch -> diagnostics.
"""

from __future__ import annotations

import copy
from contextlib import nullcontext
from typing import cast

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_positive_int, checked_once, frozen_parameters
from cadiff_torchrl.modules.denoiser import AsyncDiffusionDenoiser
from cadiff_torchrl.modules.encoder import WindowGRUEncoder
from cadiff_torchrl.modules.latent_noise import LatentNoiseEstimator
from cadiff_torchrl.modules.recurrent_encoder import RecurrentGRUEncoder, encode_blocks
from cadiff_torchrl.objectives.adm import ADMLoss

__all__ = [
    "ACTOR_LOSSES",
    "ZETA_GRAD",
    "CaDiffFrontEnd",
    "backward",
    "state_key",
]

#: Which losses train the encoder: all its table rows, the critic only, or the bisimulation
#: only (the paper's Alg. 1).
ZETA_GRAD = ("both", "critic", "bisim")


#: TorchRL's actor losses (SAC, TD3, CrossQ) evaluate the critic on the state entry the
#: critic loss reads, which carries the graph to zeta: :func:`backward` stops them at the actor.
ACTOR_LOSSES = ("loss_actor",)


def backward(
    losses: TensorDictBase,
    weights: dict[str, float],
    actor_params: list[nn.Parameter],
    *,
    retain_graph: bool = False,
) -> None:
    """Back-propagate the ``loss_*`` entries of ``losses`` named in ``weights``, each times
    its weight: an actor loss (:data:`ACTOR_LOSSES`) only into ``actor_params``
    (``torch.autograd.backward(inputs=...)``), every other loss in one ordinary backward.

    Without it, the actor loss of the RL loss behind :class:`CaDiffFrontEnd` would also
    train zeta (and theta's chain) through the critic's input.
    """
    rest: torch.Tensor | None = None
    for name, weight in weights.items():
        value = losses.get(name) * weight
        if name in ACTOR_LOSSES:
            torch.autograd.backward(value, inputs=actor_params, retain_graph=True)
        else:
            rest = value if rest is None else rest + value
    if rest is not None and rest.requires_grad:
        rest.backward(retain_graph=retain_graph)


def state_key(*, encoder: bool, theta: bool) -> str:
    """The entry the RL loss's actor and critic read: ``s_hat`` with theta on the path, else
    ``s_tilde`` with an encoder, else the observation."""
    if theta:
        return keys.STATE_DENOISED
    return keys.LATENT if encoder else keys.OBSERVATION


class CaDiffFrontEnd(nn.Module):
    """Encoder ▸ theta (▸ phi) and their ADM / bisimulation losses.

    Args:
        encoder: ``zeta`` (reads ``keys.HISTORY``, writes ``keys.LATENT``), or None:
            the policy reads the observation.
        theta: the state denoiser (writes ``keys.STATE_DENOISED``), or None.
        phi: the reward denoiser (writes ``keys.REWARD_DENOISED``), or None.
        adm_state_loss: the ADM objective of ``theta`` (None: theta is not trained).
        adm_reward_loss: the ADM objective of ``phi``.
        bisim_loss: a bisimulation loss on the update's states (reads ``keys.LATENT``,
            ``keys.STATE_DENOISED``, ``keys.ACTION``, the next latent and reward,
            ``keys.REWARD_DENOISED`` and, when its ``needs_target_encoder``,
            ``keys.LATENT_TARGET``; ``parameter_groups()`` names its own parameters):
            :class:`~cadiff_torchrl.objectives.diffusion_bisimulation.DiffusionBisimulation` (the
            paper's form or the pairwise one, on theta's samples) or
            :class:`~cadiff_torchrl.objectives.dbc.DBCBisimulationLoss`; None for none.
        noise_estimator: re-estimates theta's ``delta`` from the latent noise (None: fixed).
        zeta_grad: one of :data:`ZETA_GRAD`.
        noise_every: updates between two latent-noise estimates.
        whiten_reg: ridge of the whitening from the noise estimate.
        target_tau: soft-update rate of the pairwise form's target encoder.
        state_on_path: the RL loss reads theta's ``s_hat`` (True) or the encoder's
            ``s_tilde`` (False: theta still runs, for its guidance and the bisimulation
            target, and trains on its ADM objective, but no policy or critic reads it).
        reward_on_path: the critic's TD target reads phi's ``r_hat`` (True) or the observed
            reward (False: phi still trains and serves the bisimulation).
        estimate_delta: with ``noise_estimator``, set theta's delta from the latent-noise
            estimate (False: theta keeps its delta; the estimate serves the whitening only).
        burn_in: with a recurrent encoder (:func:`make_recurrent_encoder`), the context rows
            at the start of each replayed block (``BlockSampler``): the batch is ``(N, T)``
            blocks and the losses train on ``[:, burn_in:]``.

    Raises:
        ValueError: on an unknown ``zeta_grad``, a bisimulation loss without an encoder,
            or CaDiff's bisimulation without theta.
    """

    def __init__(
        self,
        *,
        encoder: TensorDictModuleBase | None = None,
        theta: AsyncDiffusionDenoiser | None = None,
        phi: AsyncDiffusionDenoiser | None = None,
        adm_state_loss: ADMLoss | None = None,
        adm_reward_loss: ADMLoss | None = None,
        bisim_loss: LossModule | None = None,
        noise_estimator: LatentNoiseEstimator | None = None,
        zeta_grad: str = "both",
        noise_every: int = 10,
        whiten_reg: float = 0.1,
        target_tau: float = 0.005,
        state_on_path: bool = True,
        reward_on_path: bool = True,
        estimate_delta: bool = True,
        burn_in: int = 0,
    ) -> None:
        super().__init__()
        if zeta_grad not in ZETA_GRAD:
            raise ValueError(f"zeta_grad must be one of {ZETA_GRAD}, got {zeta_grad!r}")
        check_positive_int("noise_every", noise_every)
        if not 0.0 < target_tau <= 1.0:
            raise ValueError(f"target_tau must be in (0, 1], got {target_tau!r}")
        if not whiten_reg > 0.0:
            raise ValueError(f"whiten_reg must be > 0, got {whiten_reg!r}")
        if bisim_loss is not None and encoder is None:
            raise ValueError("bisim_loss needs an encoder (it shapes zeta), got encoder=None")
        self.encoder, self.theta, self.phi = encoder, theta, phi
        self.adm_state_loss, self.adm_reward_loss = adm_state_loss, adm_reward_loss
        self.bisim_loss, self.noise_estimator = bisim_loss, noise_estimator
        self.zeta_grad = zeta_grad
        self.noise_every, self.whiten_reg, self.target_tau = noise_every, whiten_reg, target_tau
        if isinstance(burn_in, bool) or not isinstance(burn_in, int) or burn_in < 0:
            raise ValueError(f"burn_in must be an int >= 0, got {burn_in!r}")
        self.burn_in = burn_in
        self.state_on_path, self.reward_on_path = bool(state_on_path), bool(reward_on_path)
        self.estimate_delta = bool(estimate_delta)
        self.encoder_target: TensorDictModuleBase | None = None
        if bisim_loss is not None and bisim_loss.needs_target_encoder:
            self.encoder_target = copy_frozen(cast(TensorDictModuleBase, encoder))

    @property
    def out_key(self) -> str:
        """The entry the RL loss's actor and critic read (:func:`state_key`)."""
        on_path = self.theta is not None and self.state_on_path
        return state_key(encoder=self.encoder is not None, theta=on_path)

    def policy(self, actor: TensorDictModuleBase) -> TensorDictSequential:
        """encoder ▸ theta ▸ ``actor`` (whichever exist), as one flat TensorDictSequential."""
        return TensorDictSequential(
            *[m for m in (self.encoder, self.theta, actor) if m is not None]
        )

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by the names of the gradient table (docs/method.md §4)."""
        groups: dict[str, list[nn.Parameter]] = {}
        if self.encoder is not None:
            groups["encoder"] = list(self.encoder.parameters())
        if self.theta is not None:
            groups["theta"] = list(self.theta.network.parameters())
        if self.phi is not None:
            groups["phi"] = list(self.phi.network.parameters())
        if self.bisim_loss is not None:
            groups.update(self.bisim_loss.parameter_groups())
        return groups

    # ------------------------------------------------------------------ around an update
    @torch.no_grad()
    def before_update(self, batch: TensorDictBase, updates: int) -> None:
        """Re-estimate theta's latent noise and delta every ``noise_every`` updates."""
        if self.noise_estimator is None or updates % self.noise_every:
            return
        assert self.encoder is not None and self.theta is not None
        net = self.encoder.module
        if isinstance(net, RecurrentGRUEncoder):
            std = self.noise_estimator.fold(self._recurrent_noise_response(net, batch))
        else:
            net = cast(WindowGRUEncoder, net)
            window = batch.get(keys.HISTORY)
            std = self.noise_estimator.update(net, window, obs_dim=net.obs_dim)
        if self.theta.whitened:
            w, w_inv, std = self.noise_estimator.whitening(self.whiten_reg)
            self.theta.set_whitening(w, w_inv)
        if self.estimate_delta:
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
        # 1. causal states: zeta on o_t (graph) and o_{t+1}, then theta (graph to zeta)
        blocks = batch
        batch, td_t, s_tilde_next = self.causal_states(blocks)
        s_tilde_t = td_t.get(keys.LATENT) if self.encoder is not None else None
        nxt, action = batch.get(keys.NEXT), batch.get(keys.ACTION)
        rl_state = td_t.get(self.out_key)
        s_hat_t = td_t.get(keys.STATE_DENOISED) if self.theta is not None else rl_state
        next_in = self._state_inputs(nxt, s_tilde_next, guidance=False)
        if self.theta is not None:
            next_in.set(keys.PREV_STATE_DENOISED, s_hat_t.detach())
            next_in.set(keys.PREV_ACTION, action)
        with torch.no_grad():
            td_next = self._denoise_state(next_in)
        # 2. the critic's reward: phi(r_{t+1} | s_hat_t, a_t)
        reward = nxt.get(keys.REWARD)
        r_hat = reward
        if self.phi is not None:
            with torch.no_grad():
                r_hat = self.phi.denoise(reward, _guidance(s_hat_t, action))
        # 3. ADM objectives on s_tilde_{t+1} and r_{t+1}, guided by (s_hat_t, a_t), detached
        guide = {keys.PREV_STATE_DENOISED: s_hat_t.detach(), keys.PREV_ACTION: action}
        if self.adm_state_loss is not None:
            x_key = self.adm_state_loss.tensor_keys.x
            res = self.adm_state_loss(_td({x_key: td_next.get(x_key), **guide}, batch))
            out["loss_adm_state"] = res.get("loss_adm")
            out["adm_low_step_mse_state"] = res.get("adm_low_step_mse")
        if self.adm_reward_loss is not None:
            res = self.adm_reward_loss(_td({keys.REWARD: reward, **guide}, batch))
            out["loss_adm_reward"] = res.get("loss_adm")
            out["adm_low_step_mse_reward"] = res.get("adm_low_step_mse")
        # 4. bisimulation
        if self.bisim_loss is not None:
            assert s_tilde_t is not None
            zeta_t = s_tilde_t if self.zeta_grad != "critic" else s_tilde_t.detach()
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
            # zeta_grad=critic: the bisimulation reaches no encoder parameter (DBC runs its
            # own models on zeta's outputs; CaDiff's forms read the detached zeta_t)
            critic_only = self.zeta_grad == "critic"
            encoder = cast(nn.Module, self.encoder)
            frozen = frozen_parameters(encoder) if critic_only else nullcontext()
            with frozen:
                out.update(self.bisim_loss(_td(states, batch)).to_dict())
        # 5. what the RL loss reads (the critic's graph to zeta unless zeta_grad=bisim)
        if self.zeta_grad == "bisim":
            rl_state = rl_state.detach()
        rl_batch = _td(
            {
                self.out_key: rl_state,
                keys.ACTION: action,
                keys.NEXT: {
                    self.out_key: td_next.get(self.out_key),
                    keys.REWARD: r_hat if self.reward_on_path else reward,
                    keys.DONE: nxt.get(keys.DONE),
                    keys.TERMINATED: nxt.get(keys.TERMINATED),
                },
            },
            batch,
        )
        # 6. diagnostics (detached)
        if s_tilde_t is not None:
            flat = s_tilde_t.detach().reshape(-1, s_tilde_t.shape[-1])
            out["encoded_std"] = flat.std(0).mean()  # collapse monitor
        out.update(self._denoising_diagnostics(td_t, reward, r_hat))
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
        # theta off the path: its s_hat_t carries no graph (nothing differentiates through it)
        graph = torch.no_grad() if not self.state_on_path else nullcontext()
        with graph:
            td_t = self._denoise_state(self._state_inputs(batch, s_tilde_t, guidance=True))
        return batch, td_t, s_tilde_next

    def encode(
        self,
        batch: TensorDictBase,
        encoder: TensorDictModuleBase | None = None,
        with_next: bool = True,
    ) -> tuple[TensorDictBase, torch.Tensor | None, torch.Tensor | None]:
        """``(transitions, s_tilde_t, s_tilde_{t+1})``: zeta on ``o_t`` (graph to zeta) and
        ``o_{t+1}`` (no graph; None unless ``with_next``); ``encoder`` defaults to zeta.

        A window encoder reads each transition's stored windows. A recurrent encoder reads
        ``(N, T)`` blocks: one GRU pass over each block gives ``h_t`` of its rows
        ``[:, burn_in:]`` (the transitions returned, flattened), and one more step on
        ``("next", observation)`` gives ``s_tilde_{t+1}``.
        """
        encoder = self.encoder if encoder is None else encoder
        if encoder is None:
            return batch, None, None
        net = encoder.module
        if not isinstance(net, RecurrentGRUEncoder):
            s_t = encoder(batch.select(*encoder.in_keys)).get(keys.LATENT)
            if not with_next:
                return batch, s_t, None
            with torch.no_grad():
                s_next = encoder(batch.get(keys.NEXT).select(*encoder.in_keys)).get(keys.LATENT)
            return batch, s_t, s_next
        if batch.ndim != 2 or batch.shape[1] <= self.burn_in:
            raise ValueError(
                f"a recurrent encoder reads (N, T) blocks of consecutive steps with "
                f"T > burn_in={self.burn_in} (BlockSampler: sample.reshape(-1, block_len)), "
                f"got batch_size {list(batch.batch_size)}"
            )
        s_t, h_t = encode_blocks(net, batch, self.burn_in)
        rows = batch[:, self.burn_in :].reshape(-1)
        s_t, h_t = s_t.reshape(rows.numel(), -1), h_t.reshape(rows.numel(), -1)
        if not with_next:
            return rows, s_t, None
        with torch.no_grad():
            s_next, _ = net(rows.get((keys.NEXT, keys.OBSERVATION)), rows.get(keys.ACTION), h_t)
        return rows, s_t, s_next

    def _recurrent_noise_response(
        self, net: RecurrentGRUEncoder, blocks: TensorDictBase
    ) -> torch.Tensor:
        """zeta's response on the target rows to one draw of the observation noise added to
        every row of the blocks (the recurrent form of ``latent_noise_response``)."""
        assert self.noise_estimator is not None
        obs = blocks.get(keys.OBSERVATION)
        std = self.noise_estimator.obs_noise_std.to(obs)
        bumped = blocks.clone(False).set(keys.OBSERVATION, obs + std * torch.randn_like(obs))
        response = encode_blocks(net, bumped, self.burn_in)[0]
        return response - encode_blocks(net, blocks, self.burn_in)[0]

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

    def _denoising_diagnostics(self, td_t, reward, r_hat) -> dict[str, torch.Tensor]:
        """How much theta and phi change their inputs, and the deltas in use."""
        out: dict[str, torch.Tensor] = {}
        if self.theta is not None:
            x = td_t.get(self.theta.in_keys[0]).detach()
            change = (td_t.get(keys.STATE_DENOISED).detach() - x).norm(dim=-1)
            out["denoise_state_rel"] = (change / x.norm(dim=-1).clamp_min(1e-8)).mean()
            out["delta_state"] = self.theta.delta_step.detach().float()
        if self.noise_estimator is not None:
            out["latent_noise_std"] = torch.tensor(self.noise_estimator.noise_std).nan_to_num()
            out["latent_noise_top3"] = torch.tensor(self.noise_estimator.top_share(3))
        if self.phi is not None:
            out["denoise_reward_abs"] = (r_hat - reward).abs().mean()
            out["delta_reward"] = self.phi.delta_step.detach().float()
        return out


def copy_frozen(module: TensorDictModuleBase) -> TensorDictModuleBase:
    """A deep copy of ``module`` whose parameters do not require grad (a target network)."""
    return copy.deepcopy(module).requires_grad_(False)


def _td(entries: dict, like: TensorDictBase) -> TensorDict:
    return TensorDict(entries, batch_size=like.batch_size)


def _guidance(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return torch.cat([state.detach(), action.to(state.dtype)], dim=-1)
