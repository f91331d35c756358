"""Perturbation and masking transforms that turn an MDP into a P²OMDP (docs/method.md §1).

Order inside an env: mask -> clean copies -> noise (see :func:`cadiff_torchrl.make_env`).
All transforms also work appended to a replay buffer (``forward`` path) and inside
``Compose``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key, unravel_key_to_tuple
from torch import Tensor
from torchrl.data import Binary, Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import ObservationTransform, Transform

from cadiff_torchrl import keys
from cadiff_torchrl.envs.pomdp import pomdp_indices

__all__ = ["CleanCopy", "GaussianNoise", "ObservationDropout", "ObservationMask", "UniformNoise"]


def as_noise_scale(value: float | Sequence[float] | Tensor, name: str) -> Tensor:
    """Validated non-negative, finite noise scale as a float32 tensor (scalar or 1-D)."""
    if isinstance(value, (bool, str, bytes)) or not isinstance(
        value, (int, float, Sequence, Tensor)
    ):
        raise TypeError(f"{name} must be a float or a 1-D tensor, got {type(value).__name__}")
    scale = torch.as_tensor(value, dtype=torch.float32).detach().clone()
    if scale.ndim > 1:
        raise ValueError(f"{name} must be a scalar or 1-D, got shape {tuple(scale.shape)}")
    if not torch.isfinite(scale).all():
        raise ValueError(f"{name} must be finite, got {value}")
    if (scale < 0).any():
        raise ValueError(f"{name} must be >= 0, got {value}")
    return scale


def _map_present(td: TensorDictBase, in_keys: Sequence[NestedKey], fn) -> TensorDictBase:
    """Applies ``fn`` in place to each of ``in_keys`` that ``td`` holds."""
    for key in in_keys:
        value = td.get(key, default=None)
        if value is not None:
            td.set(key, fn(value))
    return td


def _unbounded_like(spec: TensorSpec) -> TensorSpec:
    """Additive noise leaves any box: the perturbed entry is unbounded, same shape/dtype."""
    return Unbounded(shape=spec.shape, device=spec.device, dtype=spec.dtype)


class _AdditiveNoise(Transform):
    """Adds ``scale * eps`` to each in_key at reset and at every step.

    Subclasses define :meth:`_draw` (the standardised noise ``eps``). Keys missing
    from a tensordict (``"reward"`` at reset) are skipped.
    """

    _scale_name = "scale"

    def __init__(
        self,
        scale: float | Sequence[float] | Tensor,
        *,
        in_keys: Sequence[NestedKey],
        generator: torch.Generator | None,
    ) -> None:
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        in_keys = list(in_keys)
        if not in_keys:
            raise ValueError("in_keys must name at least one entry")
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.register_buffer("scale", as_noise_scale(scale, self._scale_name))
        self._identity = not bool(self.scale.any())
        self.generator = generator

    def _draw(self, shape: torch.Size, device: torch.device) -> Tensor:
        raise NotImplementedError

    def _check_dim(self, last_dim: int, key: NestedKey) -> None:
        if self.scale.numel() > 1 and self.scale.numel() != last_dim:
            raise ValueError(
                f"{self._scale_name} has {self.scale.numel()} entries but {key!r} has "
                f"last dimension {last_dim}; pass a scalar or one value per dimension"
            )

    def _apply_transform(self, value: Tensor) -> Tensor:
        if self._identity:
            return value  # std == 0 draws nothing.
        scale = self.scale
        if scale.numel() > 1:
            self._check_dim(value.shape[-1], "input")
        device = value.device if self.generator is None else self.generator.device
        eps = self._draw(value.shape, device)
        if eps.device != value.device:
            eps = eps.to(value.device)
        if scale.device != value.device:
            scale = scale.to(value.device)
        return value + scale * eps

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        # Rewards are absent at reset: perturb whatever in_keys are present.
        return _map_present(tensordict_reset, self.in_keys, self._apply_transform)

    def _perturb_specs(self, spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in spec.keys(True, True):
                self._check_dim(spec[key].shape[-1], key)
                spec[key] = _unbounded_like(spec[key])
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return self._perturb_specs(observation_spec)

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        return self._perturb_specs(reward_spec)

    def __repr__(self) -> str:
        scale = self.scale.tolist()
        return f"{type(self).__name__}({self._scale_name}={scale}, in_keys={self.in_keys})"


class GaussianNoise(_AdditiveNoise):
    """Gaussian perturbation ``x <- x + std * eps``, ``eps ~ N(0, I)`` (docs/method.md §1 step 4).

    Drawn fresh at every reset and step. Applied to ``"reward"`` it perturbs the next
    tensordict's reward. Without a ``generator`` the global torch RNG is used, as in
    TorchRL's own stochastic modules; ``ParallelEnv`` seeds each worker's global RNG
    differently, so workers draw different noise.

    Args:
        std: noise scale, a scalar or one value per dimension of the last axis.
        in_keys: entries to perturb (``"observation"``, ``"reward"``, ...).
        generator: optional private random stream.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), GaussianNoise(0.1))
        >>> td = env.reset()  # the reset observation is perturbed too
    """

    _scale_name = "std"

    def __init__(
        self,
        std: float | Sequence[float] | Tensor,
        *,
        in_keys: Sequence[NestedKey] = (keys.OBSERVATION,),
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(std, in_keys=in_keys, generator=generator)

    def _draw(self, shape: torch.Size, device: torch.device) -> Tensor:
        return torch.randn(shape, generator=self.generator, device=device)


class UniformNoise(_AdditiveNoise):
    """Uniform perturbation ``x <- x + u``, ``u ~ U(-scale, scale)`` (as DMBP evaluates).

    Args:
        scale: half-width, a scalar or one value per dimension.
        in_keys: entries to perturb.
        generator: optional private random stream.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), UniformNoise(0.1))
    """

    def __init__(
        self,
        scale: float | Sequence[float] | Tensor,
        *,
        in_keys: Sequence[NestedKey] = (keys.OBSERVATION,),
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(scale, in_keys=in_keys, generator=generator)

    def _draw(self, shape: torch.Size, device: torch.device) -> Tensor:
        return torch.rand(shape, generator=self.generator, device=device) * 2.0 - 1.0


def _validated_keep(keep: Sequence[int]) -> tuple[int, ...]:
    if isinstance(keep, (str, bytes)) or not isinstance(keep, (Sequence, Tensor)):
        raise TypeError(f"keep must be a sequence of ints, got {type(keep).__name__}")
    values = [int(i) for i in (keep.tolist() if isinstance(keep, Tensor) else keep)]
    if not values:
        raise ValueError("keep must list at least one observation index, got []")
    if len(set(values)) != len(values):
        raise ValueError(f"keep has duplicate indices: {values}")
    if min(values) < 0:
        raise ValueError(f"keep indices must be >= 0, got {values}")
    return tuple(values)


class ObservationMask(ObservationTransform):
    """Keeps the listed indices of the last observation dim, in the given order (method.md §1).

    The observation spec shrinks accordingly; box bounds are sliced, not lost.

    Args:
        keep: indices to keep, e.g. ``(0, 1)`` for Pendulum-P.
        in_keys: observation entries to mask.

    Raises:
        ValueError: for empty, duplicate or negative indices (at construction) and for
            indices beyond the observed dimension (at the first spec transform or call).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ObservationMask.pomdp("Pendulum-v1", "P"))
        >>> env.observation_spec["observation"].shape
        torch.Size([2])
    """

    def __init__(
        self, keep: Sequence[int], *, in_keys: Sequence[NestedKey] = (keys.OBSERVATION,)
    ) -> None:
        in_keys = list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.keep = _validated_keep(keep)
        self._max_index = max(self.keep)
        self.register_buffer("keep_index", torch.tensor(self.keep, dtype=torch.long))

    @classmethod
    def pomdp(
        cls, env_id: str, kind: str, *, in_keys: Sequence[NestedKey] = (keys.OBSERVATION,)
    ) -> ObservationMask:
        """The "-P" (positions/angles) or "-V" (velocities) preset of ``env_id``."""
        return cls(pomdp_indices(env_id, kind), in_keys=in_keys)

    def _check_dim(self, dim: int) -> None:
        if max(self.keep) >= dim:
            raise ValueError(
                f"keep={list(self.keep)} has an index out of range for an observation of "
                f"dimension {dim} (valid: 0..{dim - 1})"
            )

    def _apply_transform(self, obs: Tensor) -> Tensor:
        if obs.shape[-1] <= self._max_index:
            self._check_dim(obs.shape[-1])
        index = self.keep_index
        if index.device != obs.device:
            index = index.to(obs.device)
        return obs.index_select(-1, index)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in observation_spec.keys(True, True):
                observation_spec[key] = self._mask_spec(observation_spec[key])
        return observation_spec

    def _mask_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        self._check_dim(observation_spec.shape[-1])
        shape = (*observation_spec.shape[:-1], len(self.keep))
        idx = list(self.keep)
        if isinstance(observation_spec, Bounded):
            return Bounded(
                low=observation_spec.space.low[..., idx],
                high=observation_spec.space.high[..., idx],
                shape=shape,
                device=observation_spec.device,
                dtype=observation_spec.dtype,
            )
        return Unbounded(shape=shape, device=observation_spec.device, dtype=observation_spec.dtype)

    def __repr__(self) -> str:
        return f"ObservationMask(keep={list(self.keep)}, in_keys={self.in_keys})"


class CleanCopy(Transform):
    """Keeps unperturbed copies: ``"observation_clean"`` and ``("next", "reward_clean")``.

    Place it after the mask and before the noise. The reward copy is registered as a
    second reward entry (so ``RewardSum`` can report the clean episode return); the
    observation copy as an observation entry. No policy, encoder, denoiser or loss may
    read a ``*_clean`` key (:func:`cadiff_torchrl.keys.is_clean_key`).

    Args:
        in_keys: entries to copy; each goes to ``<key>_clean``.

    Examples:
        >>> from torchrl.envs import Compose, GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(CleanCopy(), GaussianNoise(0.1)))
        >>> td = env.rollout(3)  # td["observation_clean"] + noise == td["observation"]
    """

    def __init__(self, *, in_keys: Sequence[NestedKey] = (keys.OBSERVATION, keys.REWARD)) -> None:
        in_keys = list(in_keys)
        if not in_keys:
            raise ValueError("in_keys must name at least one entry")
        out_keys = [_clean_key(k) for k in in_keys]
        super().__init__(in_keys=in_keys, out_keys=out_keys)

    def _apply_transform(self, value: Tensor) -> Tensor:
        return value.clone()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            value = tensordict_reset.get(in_key, default=None)
            if value is not None:  # rewards are absent at reset
                tensordict_reset.set(out_key, value.clone())
        return tensordict_reset

    def _copy_specs(self, spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key in spec.keys(True, True):
                spec[out_key] = spec[in_key].clone()
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return self._copy_specs(observation_spec)

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        return self._copy_specs(reward_spec)


def _clean_key(key: NestedKey) -> NestedKey:
    """``"reward"`` -> ``"reward_clean"``; nested keys get the suffix on their leaf."""
    path = unravel_key_to_tuple(key)
    return unravel_key((*path[:-1], f"{path[-1]}{keys.CLEAN_SUFFIX}"))


class ObservationDropout(Transform):
    """Zeroes each observation dimension independently with probability ``p`` per step.

    Beyond the paper (DMBP evaluates it). Applied at reset and step.

    Args:
        p: drop probability in [0, 1).
        in_keys: observation entries (one, if ``mask_key`` is given).
        mask_key: if given, the boolean keep-mask (True = observed) is written there.
        generator: optional private random stream.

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
        self.generator = generator

    def _apply_transform(self, obs: Tensor) -> Tensor:
        return self._drop(obs)[0]

    def _drop(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        device = self.generator.device if self.generator is not None else obs.device
        u = torch.rand(obs.shape, generator=self.generator, device=device).to(obs.device)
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
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.mask_key is not None:
            obs_spec = observation_spec[self.in_keys[0]]
            observation_spec[self.mask_key] = Binary(
                n=obs_spec.shape[-1], shape=obs_spec.shape, device=obs_spec.device, dtype=torch.bool
            )
        return observation_spec

    def __repr__(self) -> str:
        return f"ObservationDropout(p={self.p}, in_keys={self.in_keys}, mask_key={self.mask_key!r})"
