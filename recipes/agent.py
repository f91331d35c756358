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
from torchrl.data import Bounded
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from cadiff_torchrl import AsyncDiffusionDenoiser, build_cadiff
from cadiff_torchrl.frontend import CaDiffFrontEnd
from cadiff_torchrl.modules.kalman import KalmanStep
from recipes.algos import make_rl_parts
from recipes.builders import EnvStats
from recipes.settings import RunSettings


class Agent(nn.Module):
    """All trainable parts of one variant, built from the config and the env's statistics.

    Args:
        cfg: the recipe config.
        stats: the run's :class:`~recipes.builders.EnvStats` (sizes, action bounds, and the
            normalisation that ``delta="auto"`` reads the noise std in).
        run: ``cfg`` resolved (``recipes/settings.py::resolve_run``): what is built.
    """

    def __init__(self, cfg, stats: EnvStats, run: RunSettings) -> None:
        super().__init__()
        self.cfg = cfg
        self.settings = settings = run.settings  # theta's and phi's delta, what RL reads...
        self.spec = spec = run.spec  # what the library builds
        self.obs_dim, self.action_dim = stats.obs_dim, stats.action_dim
        # the state the policy reads: the latent with an encoder, else the observation
        self.state_dim = spec.state_dim(stats.obs_dim)
        obs_std = settings.get("theta.known_obs_noise", 0.0)  # raw units: normalised here
        reward_std = settings.get("phi.known_reward_noise", 0.0)
        obs_noise = torch.as_tensor(obs_std) / torch.tensor(stats.obs_scale)
        # the denoisers' known input noise in normalised units (what SURE reads)
        self.obs_noise_std: list[float] = obs_noise.expand(self.obs_dim).tolist()
        self.reward_noise_std = reward_std / stats.reward_scale

        low, high = torch.tensor(stats.action_low), torch.tensor(stats.action_high)
        action_spec = Bounded(low=low, high=high, shape=(self.action_dim,), device=cfg.device)

        def rl_loss(state_key, state_dim: int, actor_key) -> LossModule:
            rl = make_rl_parts(
                cfg,
                in_key=state_key,
                state_dim=state_dim,
                action_spec=action_spec,
                actor_key=actor_key,
            )
            self.actor, self.acting_actor = rl.actor, rl.acting_actor
            self.target_updater = rl.target_updater
            return rl.loss

        self.loss = build_cadiff(
            spec,
            self.obs_dim,
            self.action_dim,
            rl_loss,
            obs_noise_std=obs_noise.tolist(),
            reward_noise_std=self.reward_noise_std,
        )
        # one Adam over the groups of the gradient table (all learning rates are 3e-4 in the
        # paper; CrossQ's preset: 1e-3 with beta1 0.5, recipes/algos.py)
        lr, beta1 = settings["optim.lr"], settings["optim.adam_beta1"]
        groups = self.loss.param_groups(lr)
        self.optimizer = torch.optim.Adam(groups, foreach=True, betas=(beta1, 0.999))

    # ------------------------------------------------------------------ parts by name
    @property
    def frontend(self) -> CaDiffFrontEnd:
        return self.loss.frontend

    @property
    def table(self) -> dict[str, frozenset[str]]:
        """The gradient table the front-end's routing was built from."""
        return self.frontend.table

    @property
    def rl_loss(self) -> LossModule:
        return self.loss.rl_loss

    @property
    def encoder(self):
        return self.frontend.encoder

    @property
    def theta(self) -> AsyncDiffusionDenoiser | KalmanStep | None:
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
        return self.loss.module_groups()

    def before_update(self, batch: TensorDictBase, updates: int) -> None:
        self.frontend.before_update(batch, updates)

    def after_update(self) -> None:
        self.frontend.after_update()
