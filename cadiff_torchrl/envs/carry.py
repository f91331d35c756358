"""Carry a value of step ``t`` into step ``t + 1`` (the ADM guidance ``(s_hat_{t-1}, a_{t-1})``).

docs/method.md §4: at acting time theta denoises ``s_tilde_t`` guided by the previous denoised
state and action. The policy writes ``s_hat_t`` (and the env receives ``a_t``); this
transform copies them into the next step's tensordict as ``prev_*`` entries, zeros at
reset, so that the replay buffer stores each transition's guidance with it.

Unless it is an action, the source is declared as TorchRL's ``TensorDictPrimer`` declares a
recurrent state: in the state spec, so that ``ParallelEnv`` ships the policy's value to its
workers with the action, and in the observation spec, zeros at reset and the step's value
copied into ``"next"`` until the policy overwrites it. A collector's random warm-up frames
(no policy call) therefore carry zeros, as after a reset.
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

    The source must be in the step's tensordict: the reset puts zeros there and the policy
    overwrites them; a step without it raises ``KeyError`` naming the key.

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

    def _source_is_state(self) -> bool:
        """False when the source is an action key (the env already takes it as input)."""
        cached = self.__dict__.get("_state_source")
        if cached is None:
            parent = self.parent
            actions = () if parent is None else parent.full_action_spec.keys(True, True)
            cached = self.__dict__["_state_source"] = self.in_keys[0] not in actions
        return cached

    def empty_cache(self) -> None:
        self.__dict__["_state_source"] = None
        super().empty_cache()

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        zeros = self._zeros(tensordict_reset)
        tensordict_reset.set(self.out_keys[0], zeros)
        if self._source_is_state():
            tensordict_reset.set(self.in_keys[0], zeros.clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        value = tensordict.get(self.in_keys[0], default=None)
        if value is None:
            raise KeyError(
                f"CarryForward: the step's tensordict has no {self.in_keys[0]!r} to carry into "
                f"{self.out_keys[0]!r}; the policy must write it (the reset writes zeros)"
            )
        value = value.detach().to(self.dtype)
        next_tensordict.set(self.out_keys[0], value)
        if self._source_is_state() and self.in_keys[0] not in next_tensordict.keys(True, True):
            next_tensordict.set(self.in_keys[0], value)  # placeholder, as TensorDictPrimer does
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # nothing to do on stored data: the entry is already there

    def _spec(self, like: Composite) -> Unbounded:
        return Unbounded(
            shape=(*like.shape, *self.event_shape), dtype=self.dtype, device=like.device
        )

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        if self._source_is_state():
            state_spec = input_spec["full_state_spec"]
            if state_spec is None:
                state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
            state_spec[self.in_keys[0]] = self._spec(input_spec)
            input_spec["full_state_spec"] = state_spec
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_keys[0]] = self._spec(observation_spec)
        if self._source_is_state():
            observation_spec[self.in_keys[0]] = self._spec(observation_spec)
        return observation_spec
