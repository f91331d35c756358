"""One description of an agent's front-end: which parts exist, how each is set, where each
loss's gradient goes and what its replay holds (:class:`AgentSpec`). The builder
(:func:`~cadiff_torchrl.build.build_cadiff`) makes the modules and losses from it; the
recipe maps its config onto it field by field (``recipes/settings.py::agent_spec``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from cadiff_torchrl import keys

__all__ = [
    "BISIM_LOSSES",
    "GRADIENT_TABLE",
    "ZETA_GRAD",
    "AgentSpec",
    "DenoiserSpec",
    "gradient_table",
]

#: Which losses train the encoder: all its table rows, the critic only, or the bisimulation
#: only (the paper's Alg. 1).
ZETA_GRAD = ("both", "critic", "bisim")

#: The gradient table (docs/method.md §4) for ``zeta_grad="both"``: loss -> the groups it reaches.
GRADIENT_TABLE: dict[str, frozenset[str]] = {
    "loss_qvalue": frozenset({"qvalue", "encoder"}),
    "loss_actor": frozenset({"actor", "actor_encoder"}),  # its own encoder, when separate
    "loss_alpha": frozenset({"alpha"}),
    "loss_adm_state": frozenset({"theta"}),
    "loss_adm_reward": frozenset({"phi"}),
    "loss_bisim_state": frozenset({"encoder"}),
    "loss_bisim_reward": frozenset({"encoder"}),
    "loss_bisim_pairwise": frozenset({"encoder"}),
    # DBC (Zhang et al. 2021): the metric and the model losses shape the encoder too.
    "loss_bisim": frozenset({"encoder"}),
    "loss_transition": frozenset({"encoder", "dbc_transition"}),
    "loss_reward": frozenset({"encoder", "dbc_transition", "dbc_reward"}),
}

#: The bisimulation's loss entries (both CaDiff forms and DBC's): they read one zeta_t, so
#: their rows agree on the encoder.
BISIM_LOSSES = ("loss_bisim_state", "loss_bisim_reward", "loss_bisim_pairwise", "loss_bisim",
                "loss_transition", "loss_reward")  # fmt: skip


def gradient_table(
    zeta_grad: str = "both", *, theta_trains_zeta: bool = False
) -> dict[str, frozenset[str]]:
    """The table for ``zeta_grad``: ``critic`` keeps the encoder out of every non-critic loss,
    ``bisim`` keeps it out of the critic (the paper's Alg. 1: zeta trained by L_BS + L_BR).
    ``theta_trains_zeta``: theta's loss reaches zeta too, through its guidance (theta before
    zeta guided by zeta's previous latent: a self-predictive loss for the encoder)."""
    if zeta_grad not in ZETA_GRAD:
        raise ValueError(f"zeta_grad must be one of {ZETA_GRAD}, got {zeta_grad!r}")
    table = dict(GRADIENT_TABLE)
    if theta_trains_zeta:
        table["loss_adm_state"] = table["loss_adm_state"] | {"encoder"}
    for name, groups in table.items():
        critic = name == "loss_qvalue"
        if (zeta_grad == "critic" and not critic) or (zeta_grad == "bisim" and critic):
            table[name] = groups - {"encoder"}
    return table


@dataclass(frozen=True)
class DenoiserSpec:
    """One diffusion denoiser (theta or phi) and its ADM objective.

    ``delta``: an int, ``"auto"`` (from the known noise std the builder is given, the
    denoiser's own rule) or ``"estimated"`` (theta on the latent: from the latent-noise
    estimate, re-estimated during training). ``denoises=False`` keeps theta as the
    bisimulation's generator only (delta 0, the ``no_obs_denoise`` ablation).
    ``on_path``: the RL loss reads its output (theta's ``s_hat``, phi's ``r_hat``; theta on
    the observation before a recurrent zeta: zeta reads its output).
    ``guidance``: what theta is guided by, ``"carried"`` (its previous output and action,
    stored at acting time), ``"window"`` (the ``window`` noisy steps before t and their
    actions, :class:`~cadiff_torchrl.envs.previous_window.PreviousWindow`; theta on the
    observation only) or ``"latent"`` (zeta's latent of step t - 1 and the action, as acting
    computed them; theta before a recurrent zeta only). phi is guided by the RL state and
    the action.
    ``kind="kalman"``: theta on the observation is the learned Kalman step
    (:class:`~cadiff_torchrl.modules.kalman.KalmanStep`, the control a diffusion theta must
    beat); the diffusion fields then do not apply.
    """

    delta: int | Literal["auto", "estimated"] = "auto"
    on_path: bool | Literal["auto"] = False  # "auto": gated by the caller (phi: its SURE)
    denoises: bool = True
    asynchronous: bool = True  # the ADM objective; False: plain diffusion from delta (DMBP)
    whiten: bool = False  # whiten theta's latent by the noise estimate
    network: Literal["mlp", "unet"] = "mlp"
    hidden: int = 64
    num_steps: int = 500
    sampler: Literal["tweedie", "ddim", "ddpm"] = "tweedie"
    sampling_steps: int = 2
    guidance_weight: float = 0.0
    k0: int | Literal["delta"] = 1
    low_step_fraction: float = 0.0
    term_a_weight: float = 1.0
    guidance: Literal["carried", "window", "latent"] = "carried"
    window: int = 4
    kind: Literal["diffusion", "kalman"] = "diffusion"  # "kalman": the learned Kalman step


@dataclass(frozen=True)
class AgentSpec:
    """What a CaDiff front-end is made of; the defaults are our CaDiff (the recipe's
    ``variant=cadiff``, docs/method.md §6: theta and phi trained, off the RL path).

    Attributes:
        encoder: zeta's kind, ``"recurrent"`` (carried over the episode; its replay is blocks
            of consecutive steps) or ``"window"`` (a stored history window), or None (the
            policy reads the observation).
        theta_space: what theta denoises, ``"latent"`` (zeta's output) or ``"observation"``
            (the normalised observation, DMBP-style: the policy reads it without an encoder,
            and a recurrent zeta reads it with one), or None (no theta).
        theta, phi: the state and reward denoisers (None: not built).
        bisim: the bisimulation form, ``"paper"`` (1/2 E[W2] on theta's and phi's samples),
            ``"pairwise"``, ``"dbc"`` or None.
        zeta_grad: what trains zeta (:data:`ZETA_GRAD`).
        separate_actor_encoder: the actor gets its own recurrent encoder (a recurrent
            baseline: no theta, no bisimulation).
        theta_trains_zeta: theta's loss trains zeta through its guidance (the learned Kalman
            step guided by zeta's latent: its predictor's loss is then a self-predictive
            loss for the encoder; :func:`gradient_table`).
    """

    encoder: Literal["recurrent", "window"] | None = "recurrent"
    latent_dim: int = 16
    encoder_hidden: int = 64
    history: int = 16  # the window encoder's window
    burn_in: int = 16  # the recurrent encoder's warm-up rows before its targets
    block_targets: int = 8  # the recurrent encoder's transitions per replayed block
    separate_actor_encoder: bool = False
    theta_space: Literal["latent", "observation"] | None = "latent"
    theta: DenoiserSpec | None = field(
        default_factory=lambda: DenoiserSpec(delta="estimated", whiten=True)
    )
    phi: DenoiserSpec | None = field(default_factory=DenoiserSpec)
    bisim: Literal["paper", "pairwise", "dbc"] | None = "paper"
    bisim_weight: float = 1.0
    bisim_state_weight: float = 0.5
    bisim_reward_weight: float = 0.5
    bisim_c_r: float = 0.005
    bisim_c_s: float = 0.99
    bisim_num_samples: int = 2
    bisim_generation_steps: int = 2
    bisim_target_tau: float = 0.005
    gamma: float = 0.99
    zeta_grad: str = "both"
    theta_trains_zeta: bool = False
    noise_every: int = 10
    noise_momentum: float = 0.05
    whiten_reg: float = 0.1

    def __post_init__(self) -> None:
        if self.zeta_grad not in ZETA_GRAD:
            raise ValueError(f"zeta_grad must be one of {ZETA_GRAD}, got {self.zeta_grad!r}")
        if (self.theta is None) != (self.theta_space is None):
            raise ValueError(
                f"theta_space: {self.theta_space!r} with theta={self.theta!r}: a theta needs "
                "the space it denoises ('latent' or 'observation'), and no theta needs None"
            )
        if self.theta_space == "latent" and self.encoder is None:
            raise ValueError("theta_space: 'latent' needs an encoder, got encoder=None")
        if self.bisim is not None and self.encoder is None:
            raise ValueError(f"bisim: {self.bisim!r} shapes the encoder, got encoder=None")
        if self.bisim in ("paper", "pairwise") and self.theta_space != "latent":
            raise ValueError(
                f"bisim: {self.bisim!r} reads theta's samples of the latent, got "
                f"theta_space={self.theta_space!r}"
            )
        if self.theta_first and self.encoder != "recurrent":
            raise ValueError(
                "theta_space: 'observation' before an encoder needs encoder='recurrent' (the "
                f"window encoder reads stored windows of the raw observation), got {self.encoder!r}"
            )
        theta = self.theta
        if (
            theta is not None
            and theta.kind == "kalman"
            and (self.theta_space != "observation" or not theta.denoises)
        ):
            raise ValueError("theta.kind: 'kalman' denoises the observation (theta_space)")
        if theta is not None and theta.on_path == "auto" and not self.theta_first:
            raise ValueError(
                "theta.on_path: 'auto' (a gate the caller opens) is for theta before zeta, whose "
                f"output only zeta reads; got theta_space={self.theta_space!r}, "
                f"encoder={self.encoder!r}"
            )
        if self.phi is not None and self.phi.kind != "diffusion":
            raise ValueError(f"phi.kind: only 'diffusion', got {self.phi.kind!r}")
        if self.theta is not None and self.theta.guidance == "window":
            if self.theta_space != "observation":
                raise ValueError("theta.guidance: 'window' guides theta on the observation only")
            if not (isinstance(self.theta.window, int) and self.theta.window >= 1):
                raise ValueError(f"theta.window must be an int >= 1, got {self.theta.window!r}")
        if theta is not None and theta.guidance == "latent" and not self.theta_first:
            raise ValueError(
                "theta.guidance: 'latent' (zeta's previous latent) guides theta before a "
                f"recurrent zeta only, got theta_space={self.theta_space!r}, "
                f"encoder={self.encoder!r}"
            )
        if self.theta_trains_zeta and not (
            theta is not None and theta.guidance == "latent" and theta.kind == "kalman"
        ):
            raise ValueError(
                "theta_trains_zeta: theta's loss reaches zeta through zeta's latent as its "
                "guidance: needs theta.guidance='latent' and theta.kind='kalman', got "
                f"theta={theta!r}"
            )

    @property
    def bisim_terms(self) -> tuple[str, ...]:
        """The loss entries the bisimulation adds."""
        if self.bisim == "paper":
            if self.phi is not None:
                return ("loss_bisim_state", "loss_bisim_reward")
            return ("loss_bisim_state",)
        if self.bisim == "pairwise":
            return ("loss_bisim_pairwise",)
        if self.bisim == "dbc":
            return ("loss_bisim", "loss_transition", "loss_reward")
        return ()

    @property
    def gradient_table(self) -> dict[str, frozenset[str]]:
        """Loss -> the parameter groups it trains (:func:`gradient_table` of ``zeta_grad``)."""
        return gradient_table(self.zeta_grad, theta_trains_zeta=self.theta_trains_zeta)

    @property
    def theta_first(self) -> bool:
        """theta denoises the observation before zeta reads it."""
        return self.theta_space == "observation" and self.encoder is not None

    @property
    def state_on_path(self) -> bool:
        """theta's output is on the path from the start (the RL loss reads ``s_hat``, or a
        theta-first zeta does); ``"auto"``: off until the caller's gate opens it."""
        return self.theta is not None and self.theta.denoises and self.theta.on_path is True

    @property
    def reward_on_path(self) -> bool:
        """The critic reads phi's ``r_hat`` from the start (``"auto"``: off until its gate
        opens it)."""
        return self.phi is not None and self.phi.on_path is True

    @property
    def state_key(self) -> str:
        """The entry the actor and the critic read: ``s_hat`` with theta on the path, else
        ``s_tilde`` with an encoder, else the observation."""
        if self.state_on_path and not self.theta_first:
            return keys.STATE_DENOISED
        return keys.LATENT if self.encoder is not None else keys.OBSERVATION

    def state_dim(self, obs_dim: int) -> int:
        """The size of what the actor and the critic read."""
        return self.latent_dim if self.encoder is not None else obs_dim

    @property
    def replay(self) -> Literal["blocks", "transitions"]:
        """What a replay batch is: blocks of ``burn_in + block_targets`` consecutive steps of
        one stream (the recurrent encoder), else i.i.d. transitions."""
        return "blocks" if self.encoder == "recurrent" else "transitions"
