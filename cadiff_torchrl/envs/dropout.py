"""Observation dropout: each observation dimension zeroed independently per step, a random
incompleteness beside the fixed masks of :class:`~cadiff_torchrl.envs.transforms.ObservationMask`
(its stream private, as every random transform's: :mod:`cadiff_torchrl.envs.seeding`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.data import Binary, Bounded, Composite, TensorSpec
from torchrl.envs.transforms import Transform

from cadiff_torchrl import keys
from cadiff_torchrl.envs.kernels import (
    stored_locations,
)
from cadiff_torchrl.envs.seeding import RandomStream, RandomTransformMixin


def _with_zero(spec: TensorSpec) -> TensorSpec:
    """A bounded spec widened so that a dropped (zeroed) entry stays inside it."""
    if not isinstance(spec, Bounded):
        return spec
    zero = torch.zeros((), dtype=spec.space.low.dtype, device=spec.space.low.device)
    return Bounded(
        low=torch.minimum(spec.space.low, zero),
        high=torch.maximum(spec.space.high, zero),
        shape=spec.shape,
        device=spec.device,
        dtype=spec.dtype,
    )


class ObservationDropout(RandomTransformMixin, Transform):
    """Zeroes each observation dimension independently with probability ``p`` per step.

    Beyond the paper (DMBP evaluates it). Applied at reset and step. A bounded observation
    spec is widened to include the written 0. Draws from its own stream like
    :class:`GaussianNoise` (``set_seed``).

    Args:
        p: drop probability in [0, 1).
        in_keys: observation entries (one, if ``mask_key`` is given).
        mask_key: if given, the boolean keep-mask (True = observed) is written there.
        generator: optional explicit generator (see :class:`GaussianNoise`).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> dropout = ObservationDropout(0.2, mask_key="obs_mask")
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), dropout)
    """

    def __init__(
        self,
        p: float,
        *,
        in_keys: Sequence[NestedKey] = (keys.OBSERVATION,),
        mask_key: NestedKey | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        stream = RandomStream(generator)
        if isinstance(p, bool) or not isinstance(p, (int, float)):
            raise TypeError(f"p must be a float, got {type(p).__name__}")
        if not (math.isfinite(p) and 0.0 <= p < 1.0):
            raise ValueError(f"p must be in [0, 1), got {p}")
        in_keys = list(in_keys)
        if mask_key is not None and len(in_keys) != 1:
            raise ValueError(f"mask_key needs exactly one in_key, got in_keys={in_keys}")
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.p = float(p)
        self.mask_key = mask_key
        self._stream = stream

    def _apply_transform(self, obs: Tensor) -> Tensor:
        return self._drop(obs)[0]

    def _drop(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        gen = self.generator
        u = torch.rand(obs.shape, generator=gen, device=gen.device).to(obs.device)
        kept = u >= self.p
        return obs * kept.to(obs.dtype), kept

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            obs = next_tensordict.get(key, default=None)
            if obs is None:
                continue
            dropped, kept = self._drop(obs)
            next_tensordict.set(key, dropped)
            if self.mask_key is not None:
                next_tensordict.set(self.mask_key, kept)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On stored data: each in_key at the root and under ``"next"`` (each entry once),
        the keep-mask beside it."""
        for where in stored_locations(tensordict, self.in_keys, "ObservationDropout"):
            dropped, kept = self._drop(tensordict.get(where))
            tensordict.set(where, dropped)
            if self.mask_key is not None:
                nested = isinstance(where, tuple) and where[0] == "next"
                tensordict.set(
                    unravel_key(("next", self.mask_key)) if nested else self.mask_key, kept
                )
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in observation_spec.keys(True, True):
                observation_spec[key] = _with_zero(observation_spec[key])
        if self.mask_key is not None:
            obs_spec = observation_spec[self.in_keys[0]]
            observation_spec[self.mask_key] = Binary(
                n=obs_spec.shape[-1], shape=obs_spec.shape, device=obs_spec.device, dtype=torch.bool
            )
        return observation_spec

    def __repr__(self) -> str:
        return f"ObservationDropout(p={self.p}, in_keys={self.in_keys}, mask_key={self.mask_key!r})"
