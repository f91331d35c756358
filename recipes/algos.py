"""The off-policy RL loss behind the CaDiff front-end: TorchRL's ``SACLoss``, ``TD3Loss`` or
``CrossQLoss``, unchanged, with the actor and critic each needs (``algo=sac|td3|crossq``).

Every loss reads the state under one key (the front-end's ``out_key``) at the root and under
``"next"``, ``"action"`` and ``("next", "reward")``: the keys TorchRL's losses read by
default. Sizes follow TorchRL's own recipes (two 256-unit layers, two critics); CrossQ's
critic has ``BatchRenorm1d`` layers and no target network (Bhatt et al., 2024).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    BatchRenorm1d,
    ProbabilisticActor,
    TanhModule,
    TanhNormal,
    ValueOperator,
)
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import CrossQLoss, LossModule, SACLoss, SoftUpdate, TD3Loss

from cadiff_torchrl import keys

ALGOS = ("sac", "td3", "crossq")

#: What ``"auto"`` means per algo for ``optim.policy_delay``, ``optim.lr``, ``optim.adam_beta1``
#: and ``network.critic_hidden`` (None: ``network.hidden``). TD3: TorchRL's TD3 recipe.
#: CrossQ: Bhatt et al. (2024), with a 1,024-wide critic instead of their 2,048 (this CPU);
#: at the recipe's SAC settings CrossQ's critic does not fit (docs/recipe.md).
ALGO_DEFAULTS: dict[str, dict] = {
    "sac": dict(policy_delay=1, lr=3e-4, adam_beta1=0.9, critic_hidden=None),
    "td3": dict(policy_delay=2, lr=3e-4, adam_beta1=0.9, critic_hidden=None),
    "crossq": dict(policy_delay=3, lr=1e-3, adam_beta1=0.5, critic_hidden=1024),
}


def algo_settings(cfg) -> dict:
    """Every ``"auto"`` of :data:`ALGO_DEFAULTS` resolved for ``cfg.algo``."""
    return {name: algo_setting(cfg, name) for name in ALGO_DEFAULTS[cfg.algo]}


def algo_setting(cfg, name: str):
    """``optim.<name>`` / ``network.<name>`` of ``cfg``, with ``"auto"`` resolved for its algo."""
    value = cfg.network.critic_hidden if name == "critic_hidden" else cfg.optim[name]
    if value != "auto":
        return value
    default = ALGO_DEFAULTS[cfg.algo][name]
    return cfg.network.hidden if default is None else default


#: CrossQ's BatchRenorm: plain batch normalisation for this many updates, then
#: renormalisation by the running statistics. TorchRL's ``BatchRenorm1d`` defaults to 10,000;
#: the CrossQ recipes of TorchRL (sota-implementations) and of SB3-contrib use 100,000, and
#: the abrupt switch at 10,000 updates fell inside a Pendulum run's budget (docs/recipe.md).
CROSSQ_RENORM_WARMUP = 100_000

#: TD3's noise, as fractions of the half-range of the actions (Fujimoto et al., 2018: std 0.1
#: for exploration; 0.2, clipped at 0.5, for target-policy smoothing).
TD3_EXPLORATION_STD, TD3_POLICY_NOISE, TD3_NOISE_CLIP = 0.1, 0.2, 0.5


@dataclass
class RLParts:
    """What an algo contributes: its TorchRL loss, the actor it trains, what acts in the
    env (the actor, plus exploration noise for TD3) and the target updater (None: CrossQ)."""

    loss: LossModule
    actor: TensorDictModuleBase
    acting_actor: TensorDictModuleBase
    target_updater: SoftUpdate | None


def make_rl_parts(
    cfg, *, in_key: str, state_dim: int, action_spec: Bounded, actor_key: str | None = None
) -> RLParts:
    """The actor, critic and TorchRL loss of ``cfg.algo`` on the state entry ``in_key``
    (the actor on ``actor_key`` when it has its own encoder; default ``in_key``)."""
    actor_key = in_key if actor_key is None else actor_key
    hidden, gamma = cfg.network.hidden, cfg.optim.gamma
    action_dim = action_spec.shape[-1]
    # the actor first, then the critic: the initialisation order of the parameters
    if cfg.algo == "td3":
        actor: TensorDictModuleBase = _deterministic_actor(
            actor_key, state_dim, action_dim, action_spec, hidden
        )
        if actor_key != in_key:  # TD3Loss's actor loss evaluates the critic on the actor's
            # input entries only: the critic's state passes through the actor unchanged
            passing = TensorDictModule(nn.Identity(), in_keys=[in_key], out_keys=[in_key])
            actor = TensorDictSequential(passing, actor)
    else:
        actor = _stochastic_actor(
            actor_key,
            state_dim,
            action_dim,
            action_spec,
            hidden,
            batch_renorm=cfg.network.actor_batch_renorm,
        )
    qvalue = _critic(
        in_key,
        state_dim + action_dim,
        algo_setting(cfg, "critic_hidden"),
        batch_renorm=cfg.algo == "crossq",
    )
    if cfg.algo == "td3":
        half_range = float((action_spec.space.high - action_spec.space.low).mean()) / 2
        loss: LossModule = TD3Loss(
            actor_network=actor,
            qvalue_network=qvalue,
            action_spec=action_spec,
            num_qvalue_nets=2,
            loss_function="l2",
            policy_noise=TD3_POLICY_NOISE * half_range,
            noise_clip=TD3_NOISE_CLIP * half_range,
        )
        noise = AdditiveGaussianModule(
            spec=action_spec,
            sigma_init=TD3_EXPLORATION_STD * half_range,
            sigma_end=TD3_EXPLORATION_STD * half_range,
            device=action_spec.device,
        )
        acting: TensorDictModuleBase = TensorDictSequential(actor, noise)
    else:
        # a BatchRenorm actor acts on its running statistics (one env step is a batch of 1)
        acting = _ActsInEvalMode(actor) if cfg.network.actor_batch_renorm else actor
        common = dict(
            actor_network=actor,
            qvalue_network=qvalue,
            num_qvalue_nets=2,
            loss_function="l2",
            alpha_init=1.0,
            target_entropy=cfg.optim.target_entropy,
            action_spec=action_spec,
        )
        sac = cfg.algo == "sac"
        loss = SACLoss(**common, delay_qvalue=True) if sac else CrossQLoss(**common)
        _ = loss.target_entropy  # registers its lazy buffer, so state_dicts match
    loss.make_value_estimator(gamma=gamma)
    updater = SoftUpdate(loss, tau=cfg.optim.tau) if cfg.algo != "crossq" else None
    return RLParts(loss=loss, actor=actor, acting_actor=acting, target_updater=updater)


class _BatchRenormCritic(nn.Module):
    """CrossQ's critic: BatchRenorm on the (state, action) input and after each hidden layer."""

    def __init__(self, in_features: int, hidden: int) -> None:
        super().__init__()
        self.input_norm = BatchRenorm1d(in_features, warmup_steps=CROSSQ_RENORM_WARMUP)
        self.mlp = MLP(
            in_features=in_features,
            num_cells=[hidden, hidden],
            out_features=1,
            activation_class=nn.ReLU,
            norm_class=BatchRenorm1d,
            norm_kwargs={"num_features": hidden, "warmup_steps": CROSSQ_RENORM_WARMUP},
        )

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.input_norm(torch.cat(inputs, -1)))


def _critic(in_key: str, in_features: int, hidden: int, *, batch_renorm: bool) -> ValueOperator:
    """Q(s, a): two ReLU layers; CrossQ's with BatchRenorm (:class:`_BatchRenormCritic`)."""
    if batch_renorm:
        net: nn.Module = _BatchRenormCritic(in_features, hidden)
    else:
        net = MLP(
            in_features=in_features,
            num_cells=[hidden, hidden],
            out_features=1,
            activation_class=nn.ReLU,
        )
    return ValueOperator(net, in_keys=[in_key, keys.ACTION])


class _RowBatchRenorm(BatchRenorm1d):
    """``BatchRenorm1d`` over the last dimension of any batch shape (an env step's ``(F,)``
    too), with CrossQ's warm-up."""

    def __init__(self, num_features: int) -> None:
        super().__init__(num_features, warmup_steps=CROSSQ_RENORM_WARMUP)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.reshape(-1, x.shape[-1])).reshape(x.shape)


class _ActsInEvalMode(TensorDictModuleBase):
    """The actor as it acts: its BatchRenorm layers on their running statistics (eval mode),
    then back to the mode it was in (the loss trains it in train mode, as CrossQLoss does)."""

    def __init__(self, actor: TensorDictModuleBase) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys, self.out_keys = actor.in_keys, actor.out_keys

    def forward(self, tensordict):
        training = self.actor.training
        self.actor.eval()
        try:
            return self.actor(tensordict)
        finally:
            self.actor.train(training)


def _stochastic_actor(
    in_key: str,
    state_dim: int,
    action_dim: int,
    action_spec: Bounded,
    hidden: int,
    *,
    batch_renorm: bool = False,
) -> ProbabilisticActor:
    norm = {"norm_class": _RowBatchRenorm, "norm_kwargs": {"num_features": hidden}}
    net = nn.Sequential(
        MLP(
            in_features=state_dim,
            num_cells=[hidden, hidden],
            out_features=2 * action_dim,
            activation_class=nn.ReLU,
            **(norm if batch_renorm else {}),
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


def _deterministic_actor(
    in_key: str, state_dim: int, action_dim: int, action_spec: Bounded, hidden: int
) -> TensorDictSequential:
    net = MLP(
        in_features=state_dim,
        num_cells=[hidden, hidden],
        out_features=action_dim,
        activation_class=nn.ReLU,
    )
    return TensorDictSequential(
        TensorDictModule(net, in_keys=[in_key], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=[keys.ACTION], spec=action_spec),
    )
