"""Carry a value of step ``t`` into step ``t + 1`` (the ADM guidance ``(s_hat_{t-1}, a_{t-1})``).

docs/method.md §4: at acting time theta denoises ``s_tilde_t`` guided by the previous denoised
state and action. The policy writes ``s_hat_t`` (and the env receives ``a_t``); this
transform copies them into the next step's tensordict as ``prev_*`` entries, zeros at
reset, so that the replay buffer stores each transition's guidance with it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["CarryForward"]


class CarryForward(Transform):
    """Writes ``next[out_key] = td[in_key]`` at every step and zeros at reset.

    When the source is absent at a step (e.g. warm-up frames of a random policy, which
    write no ``s_hat``), zeros are written, as at reset.

    Args:
        in_key: entry of step ``t`` written by the policy (or the action).
        out_key: entry of step ``t + 1`` that receives it.
        shape: event shape of the entry, e.g. ``(latent_dim,)``.
        dtype: its dtype.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> carry = CarryForward("action", "prev_action", shape=(1,))
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), carry)
        >>> td = env.rollout(3)
        >>> bool((td["next", "prev_action"] == td["action"]).all())
        True
    """

    def __init__(
        self,
        in_key: NestedKey,
        out_key: NestedKey,
        *,
        shape: Sequence[int],
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.event_shape = torch.Size(shape)
        self.dtype = dtype

    def _zeros(self, td: TensorDictBase) -> torch.Tensor:
        return torch.zeros(*td.batch_size, *self.event_shape, dtype=self.dtype, device=td.device)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        tensordict_reset.set(self.out_keys[0], self._zeros(tensordict_reset))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        value = tensordict.get(self.in_keys[0], default=None)
        if value is None:
            value = self._zeros(next_tensordict)
        next_tensordict.set(self.out_keys[0], value.detach().to(self.dtype))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # nothing to do on stored data: the entry is already there

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, *self.event_shape),
            dtype=self.dtype,
            device=observation_spec.device,
        )
        return observation_spec
