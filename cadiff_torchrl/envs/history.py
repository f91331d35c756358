"""Fixed window of the last ``H`` (observation, previous action) pairs (docs/method.md §3).

The P²OMDP is not Markov in ``o_t``, so the encoder reads a history. Here the history
is a window built by an env transform and stored with every step, so a replay buffer
samples i.i.d. transitions whose ``("next", history)`` entry is the window at ``t + 1``
(see ``docs/encoder.md`` for why this design was chosen over a collector-carried GRU
state).

Row layout of a window of shape ``(*batch, H, obs_dim + action_dim + 1)``, oldest row
first: ``[o_j, a_{j-1}, valid]``. ``a_{j-1}`` is the action that led to ``o_j`` (zeros at
the first step of an episode) and ``valid`` is 1 for real rows, 0 for padding. Windows
are left-padded with zero rows, so the valid rows are always a contiguous suffix and
nothing of a previous episode survives a reset.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int

__all__ = [
    "DEFAULT_HISTORY",
    "HistoryWindow",
    "encoder_transforms",
    "history_from_trajectory",
    "history_row_dim",
    "next_history",
]

#: Default window length H: on Pendulum-P a 16-step window recovers the hidden angular
#: velocity with R^2 0.996 (noise 0.1) / 0.947 (noise 0.5); H = 8 gives 0.990 / 0.833
#: (benchmarks/experiments/bench_encoder.py, docs/encoder.md).
DEFAULT_HISTORY = 16


def history_row_dim(obs_dim: int, action_dim: int) -> int:
    """Width of one window row: ``obs_dim + action_dim + 1`` (the validity flag)."""
    return obs_dim + action_dim + 1


def _row(obs: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
    """One valid row ``[o_j, a_{j-1}, 1]`` of shape ``(*batch, row_dim)``."""
    prev_action = prev_action.to(obs.dtype)
    return torch.cat([obs, prev_action, torch.ones_like(obs[..., :1])], dim=-1)


class HistoryWindow(Transform):
    """Env transform writing the window of the last ``history`` (obs, prev action) rows.

    Stateless: the window at ``t + 1`` is computed from the window at ``t`` read from the
    input tensordict, so it works unchanged in batched envs, ``ParallelEnv`` and
    collectors (partial resets included). Append it *after* masking and perturbation so
    that it stores what the agent sees.

    Args:
        history: window length ``H`` (>= 1).
        observation_key: observation entry, shape ``(*batch, obs_dim)``.
        action_key: action entry, shape ``(*batch, action_dim)``.
        out_key: where the window ``(*batch, H, obs_dim + action_dim + 1)`` is written.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), HistoryWindow(history=4))
        >>> env.reset()[keys.HISTORY].shape
        torch.Size([4, 5])
    """

    invertible = False

    def __init__(
        self,
        *,
        history: int,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        out_key: NestedKey = keys.HISTORY,
    ) -> None:
        check_int("history", history)
        if keys.is_clean_key(observation_key):
            raise ValueError(f"observation_key must not be a clean key, got {observation_key!r}")
        super().__init__(in_keys=[observation_key, action_key], out_keys=[out_key])
        self.history = history
        self.observation_key = observation_key
        self.action_key = action_key
        self.out_key = out_key

    def _fresh(self, obs: torch.Tensor, action_dim: int) -> torch.Tensor:
        """Window at an episode's first step: zero padding, then ``[o_0, 0, 1]``."""
        prev_action = obs.new_zeros((*obs.shape[:-1], action_dim))
        row = _row(obs, prev_action)
        window = row.new_zeros((*row.shape[:-1], self.history, row.shape[-1]))
        window[..., -1, :] = row
        return window

    def _action_dim(self) -> int:
        parent = self.parent
        if parent is None:
            raise RuntimeError("HistoryWindow must be attached to an env before use")
        return parent.full_action_spec[self.action_key].shape[-1]

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # Sub-envs that are not reset keep their window: EnvBase.reset merges the reset
        # output under the "_reset" mask (torchrl.envs.utils._update_during_reset).
        obs = tensordict_reset.get(self.observation_key)
        tensordict_reset.set(self.out_key, self._fresh(obs, self._action_dim()))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(self.out_key, None)
        if window is None:
            raise KeyError(
                f"HistoryWindow: the input tensordict has no {self.out_key!r} entry; "
                "step from a tensordict returned by reset() / step_mdp()"
            )
        next_obs = next_tensordict.get(self.observation_key)
        next_tensordict.set(
            self.out_key, next_history(window, next_obs, tensordict.get(self.action_key))
        )
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "HistoryWindow is an env transform; build windows offline with history_from_trajectory"
        )

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise TypeError(f"expected a Composite observation spec, got {observation_spec}")
        obs_spec = observation_spec[self.observation_key]
        parent = self.parent
        if parent is None:
            raise RuntimeError("HistoryWindow must be attached to an env before use")
        action_spec = parent.full_action_spec[self.action_key]
        batch = observation_spec.shape
        for name, spec in (("observation", obs_spec), ("action", action_spec)):
            if len(spec.shape) != len(batch) + 1:
                raise ValueError(
                    f"HistoryWindow needs a flat {name} of shape (*batch, dim), got {spec.shape}"
                )
        row_dim = history_row_dim(obs_spec.shape[-1], action_spec.shape[-1])
        observation_spec[self.out_key] = Unbounded(
            shape=(*batch, self.history, row_dim), dtype=obs_spec.dtype, device=obs_spec.device
        )
        return observation_spec


def history_from_trajectory(
    observation: torch.Tensor, action: torch.Tensor, is_init: torch.Tensor, *, history: int
) -> torch.Tensor:
    """Offline windows for a stored trajectory, equal to what ``HistoryWindow`` writes online.

    Steps before the first element of the trajectory are unknown and appear as padding,
    so the result equals the online windows when the trajectory starts at a reset.

    Args:
        observation: ``(*batch, T, obs_dim)``, ``o_t``.
        action: ``(*batch, T, action_dim)``, ``a_t`` taken at ``o_t``.
        is_init: ``(*batch, T)`` bool (or ``(*batch, T, 1)``), True at an episode's first step.
        history: window length ``H``.

    Returns:
        ``(*batch, T, H, obs_dim + action_dim + 1)``: the window at each ``t``.
    """
    check_int("history", history)
    if is_init.shape == (*observation.shape[:-1], 1):
        is_init = is_init.squeeze(-1)
    if observation.shape[:-1] != action.shape[:-1] or is_init.shape != observation.shape[:-1]:
        raise ValueError(
            "observation, action and is_init must share (*batch, T); got "
            f"{tuple(observation.shape)}, {tuple(action.shape)}, {tuple(is_init.shape)}"
        )
    is_init = is_init.bool()
    # prev action of o_t: a_{t-1}, zero at an episode start (or before the data starts).
    prev_action = torch.cat([torch.zeros_like(action[..., :1, :]), action[..., :-1, :]], dim=-2)
    prev_action = prev_action * (~is_init).unsqueeze(-1).to(prev_action.dtype)
    rows = _row(observation, prev_action)  # (*batch, T, F)
    episode = torch.cumsum(is_init.long(), dim=-1)  # episode id of each step
    pad_rows = rows.new_zeros((*rows.shape[:-2], history - 1, rows.shape[-1]))
    pad_ids = episode.new_full((*episode.shape[:-1], history - 1), -1)
    rows = torch.cat([pad_rows, rows], dim=-2).unfold(-2, history, 1)  # (*b, T, F, H)
    ids = torch.cat([pad_ids, episode], dim=-1).unfold(-1, history, 1)  # (*b, T, H)
    same_episode = ids == episode.unsqueeze(-1)
    return rows.transpose(-1, -2) * same_episode.unsqueeze(-1).to(rows.dtype)


def next_history(
    window: torch.Tensor, next_observation: torch.Tensor, action: torch.Tensor
) -> torch.Tensor:
    """Window at ``t + 1``: drop the oldest row, append ``[o_{t+1}, a_t, 1]``.

    This is exactly what :class:`HistoryWindow` stores under ``("next", ...)`` (a reset
    only changes the *following* root window), so a replay buffer may drop the
    ``("next", history)`` entry to halve the window memory and rebuild it at sample time.

    Args:
        window: ``(*batch, H, obs_dim + action_dim + 1)``, the window at ``t``.
        next_observation: ``(*batch, obs_dim)``, ``o_{t+1}``.
        action: ``(*batch, action_dim)``, ``a_t``.

    Returns:
        ``(*batch, H, obs_dim + action_dim + 1)``.
    """
    batch = window.shape[:-2]
    width = next_observation.shape[-1] + action.shape[-1] + 1
    if not (
        next_observation.shape[:-1] == action.shape[:-1] == batch and window.shape[-1] == width
    ):
        raise ValueError(
            f"window {tuple(window.shape)} does not match next_observation "
            f"{tuple(next_observation.shape)} and action {tuple(action.shape)}"
        )
    row = _row(next_observation, action)
    return torch.cat([window[..., 1:, :], row.unsqueeze(-2)], dim=-2)


def encoder_transforms(
    env: EnvBase,
    *,
    history: int = DEFAULT_HISTORY,
    observation_key: NestedKey = keys.OBSERVATION,
    action_key: NestedKey = keys.ACTION,
    out_key: NestedKey = keys.HISTORY,
) -> TransformedEnv:
    """Append the transforms the encoder needs (one :class:`HistoryWindow`) to ``env``.

    Call it last, after masking and perturbation, so the window holds what the agent sees.
    A ``TransformedEnv`` gets the transform appended in place; any other env is wrapped.

    Args:
        env: the (perturbed) environment.
        history: window length ``H`` (default :data:`DEFAULT_HISTORY`).
        observation_key: observation entry to stack.
        action_key: action entry to stack (as the previous action).
        out_key: window entry, ``keys.HISTORY`` by default.

    Returns:
        The env with the window transform.
    """
    transform = HistoryWindow(
        history=history, observation_key=observation_key, action_key=action_key, out_key=out_key
    )
    if isinstance(env, TransformedEnv):
        env.append_transform(transform)
        return env
    return TransformedEnv(env, transform)
