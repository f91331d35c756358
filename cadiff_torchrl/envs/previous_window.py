"""The steps before ``t`` as theta's guidance on the observation (DMBP's short window).

theta on the observation (``DenoiserSpec(guidance="window")``) denoises ``o_t`` guided by the
``k`` noisy steps before it and their actions: rows ``[o_j, a_j, valid]`` for
``j = t - k, ..., t - 1``, oldest first, flattened to ``k * (obs_dim + action_dim + 1)``.
``o_t`` is not in it (a window that held it would let the denoiser copy its input), and
``a_{t-1}``, the action that led to ``o_t``, is in its last row. Rows before an episode's
first step are zeros, their ``valid`` flag 0.

The window at ``t + 1`` is a function of step ``t``'s entries alone (:func:`next_window`),
so the transform is stateless (``ParallelEnv``, partial resets) and a replay buffer need not
store the ``("next", ...)`` copy: an update rebuilds it from the root.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_int
from cadiff_torchrl.envs.history import _row, history_row_dim

__all__ = ["PreviousWindow", "next_window", "window_dim", "window_from_trajectory"]


def window_dim(window: int, obs_dim: int, action_dim: int) -> int:
    """The flattened window's width: ``window`` rows of ``obs_dim + action_dim + 1``."""
    return window * history_row_dim(obs_dim, action_dim)


def next_window(window: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The window at ``t + 1`` from the window, ``o_t`` and ``a_t`` of step ``t``: the oldest
    row dropped, ``[o_t, a_t, 1]`` appended."""
    row = _row(obs, action)  # the history window's row layout, with a_t in a_{j-1}'s place
    width = row.shape[-1]
    if window.shape[-1] % width or window.shape[:-1] != obs.shape[:-1]:
        raise ValueError(
            f"window {tuple(window.shape)} does not hold rows of o_t {tuple(obs.shape)} and "
            f"a_t {tuple(action.shape)} (width {width})"
        )
    return torch.cat([window[..., width:], row.to(window.dtype)], dim=-1)


def window_from_trajectory(
    observation: torch.Tensor, action: torch.Tensor, is_init: torch.Tensor, *, window: int
) -> torch.Tensor:
    """The windows :class:`PreviousWindow` writes along one stream ``[T]`` of steps from a
    reset (``is_init`` True at each episode's first step): ``(T, window_dim)``."""
    check_int("window", window)
    out = [observation.new_zeros(window_dim(window, observation.shape[-1], action.shape[-1]))]
    for t in range(1, observation.shape[0]):
        prev = next_window(out[-1], observation[t - 1], action[t - 1])
        out.append(torch.zeros_like(prev) if bool(is_init[t]) else prev)
    return torch.stack(out)


class PreviousWindow(Transform):
    """Env transform writing the window of the ``window`` steps before ``t``
    (:data:`keys.PREV_WINDOW`); zeros at reset. Append it after the perturbation and the
    normalisation, so that it holds what the agent sees.

    Args:
        window: how many previous steps ``k`` (>= 1).
        observation_key, action_key: the entries stacked.
        out_key: where the flattened window is written.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), PreviousWindow(window=4))
        >>> env.rollout(3)[keys.PREV_WINDOW].shape
        torch.Size([3, 20])
    """

    invertible = False

    def __init__(
        self,
        *,
        window: int,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        out_key: NestedKey = keys.PREV_WINDOW,
    ) -> None:
        check_int("window", window)
        if keys.is_clean_key(observation_key):
            raise ValueError(f"observation_key must not be a clean key, got {observation_key!r}")
        super().__init__(in_keys=[observation_key, action_key], out_keys=[out_key])
        self.window = window

    def _width(self, observation_spec: Composite) -> int:
        parent = self.parent
        if parent is None:
            raise RuntimeError("PreviousWindow must be attached to an env before use")
        obs_dim = observation_spec[self.in_keys[0]].shape[-1]
        return window_dim(self.window, obs_dim, parent.full_action_spec[self.in_keys[1]].shape[-1])

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        obs = tensordict_reset.get(self.in_keys[0])
        width = self._width(self.parent.full_observation_spec)
        tensordict_reset.set(self.out_keys[0], obs.new_zeros((*obs.shape[:-1], width)))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(self.out_keys[0], None)
        if window is None:
            raise KeyError(
                f"PreviousWindow: the input tensordict has no {self.out_keys[0]!r}; step from a "
                "tensordict returned by reset() / step_mdp()"
            )
        obs, action = tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])
        next_tensordict.set(self.out_keys[0], next_window(window, obs, action))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # stored data already holds its windows

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs_spec = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, self._width(observation_spec)),
            dtype=obs_spec.dtype,
            device=obs_spec.device,
        )
        return observation_spec
