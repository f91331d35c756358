"""Perturbation and masking transforms that turn an MDP into a P²OMDP (docs/method.md §1).

Order inside an env: mask -> clean copies -> noise (see :func:`cadiff_torchrl.make_env`,
which uses the fused :class:`~cadiff_torchrl.envs.perturbation.Perturbation`; these separate
transforms are for composing by hand). All of them also work inside ``Compose`` and on
stored data (a replay buffer's transform, ``forward``), where they act on each key at the
root and under ``"next"``.

Random transforms draw from a private stream (:mod:`cadiff_torchrl.envs.seeding`):
OS-seeded in every process until ``set_seed``. Their configuration (noise scale, kept
indices) is saved in ``state_dict``; loading one reconfigures the transform, data and
specs alike, and a state dict without those entries (``EnvCreator`` shares only
tensordicts) leaves the transform as built.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key, unravel_key_to_tuple
from torch import Tensor
from torchrl.data import Composite
from torchrl.envs.transforms import ObservationTransform, Transform

from cadiff_torchrl import keys
from cadiff_torchrl.envs.kernels import (
    ConfiguredTransform,
    add_noise,
    apply_to_stored,
    as_noise_scale,
    check_keep_dim,
    check_noise_width,
    map_present,
    mask_spec,
    stored_keys,
    unbounded_like,
    validated_keep,
)
from cadiff_torchrl.envs.pomdp import pomdp_indices
from cadiff_torchrl.envs.seeding import RandomStream, RandomTransformMixin

__all__ = ["CleanCopy", "GaussianNoise", "ObservationMask", "UniformNoise"]


class _AdditiveNoise(RandomTransformMixin, ConfiguredTransform):
    """Adds ``scale * eps`` to each in_key at reset and at every step.

    Subclasses define :meth:`_draw` (the standardised noise ``eps``). Keys missing
    from a tensordict (``"reward"`` at reset) are skipped.
    """

    _scale_name = "scale"
    _config_names = ("scale",)
    scale: Tensor

    def __init__(
        self,
        scale: float | Sequence[float] | Tensor,
        *,
        in_keys: Sequence[NestedKey],
        generator: torch.Generator | None,
    ) -> None:
        stream = RandomStream(generator)
        in_keys = list(in_keys)
        if not in_keys:
            raise ValueError("in_keys must name at least one entry")
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.register_buffer("scale", as_noise_scale(scale, self._scale_name))
        self._identity = not bool(self.scale.any())
        self._stream = stream

    def _reconfigure(self, values: dict[str, Tensor]) -> None:
        scale = as_noise_scale(values["scale"], self._scale_name).to(self.scale.device)
        self.scale = scale
        self._identity = not bool(scale.any())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return apply_to_stored(self, tensordict)

    def _draw(self, shape: torch.Size, device: torch.device) -> Tensor:
        raise NotImplementedError

    def _apply_transform(self, value: Tensor) -> Tensor:
        if self._identity:
            return value  # std == 0 draws nothing.
        check_noise_width(self._scale_name, self.scale, value.shape[-1], "the input")
        return add_noise(value, self.scale, self._draw(value.shape, self.generator.device))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        # Rewards are absent at reset: perturb whatever in_keys are present.
        return map_present(tensordict_reset, self.in_keys, self._apply_transform)

    def _perturb_specs(self, spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in spec.keys(True, True):
                check_noise_width(self._scale_name, self.scale, spec[key].shape[-1], repr(key))
                spec[key] = unbounded_like(spec[key])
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
    tensordict's reward. Without a ``generator`` the transform draws from its own stream,
    seeded from OS entropy in each process until :meth:`set_seed` (so forked and spawned
    ``ParallelEnv`` workers never share noise); ``PerturbedEnv.set_seed`` seeds it.

    Args:
        std: noise scale, a scalar or one value per dimension of the last axis.
        in_keys: entries to perturb (``"observation"``, ``"reward"``, ...).
        generator: optional explicit generator, used as is (its owner seeds it).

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
        generator: optional explicit generator (see :class:`GaussianNoise`).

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


class ObservationMask(ConfiguredTransform, ObservationTransform):
    """Keeps the listed indices of the last observation dim, in the given order (method.md §1).

    The observation spec shrinks accordingly; box bounds are sliced, not lost.

    Args:
        keep: indices to keep, e.g. ``(0, 1)`` for Pendulum-P.
        in_keys: observation entries to mask.

    On stored data (a replay buffer's transform) both the observation and the next
    observation are masked.

    Raises:
        ValueError: for empty, duplicate or negative indices (at construction) and for
            indices beyond the observed dimension (at the first spec transform or call).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ObservationMask.pomdp("Pendulum-v1", "P"))
        >>> env.observation_spec["observation"].shape
        torch.Size([2])
    """

    _config_names = ("keep_index",)
    keep_index: Tensor

    def __init__(
        self, keep: Sequence[int], *, in_keys: Sequence[NestedKey] = (keys.OBSERVATION,)
    ) -> None:
        in_keys = list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.keep = validated_keep(keep)
        self._max_index = max(self.keep)
        self.register_buffer("keep_index", torch.tensor(self.keep, dtype=torch.long))

    def _reconfigure(self, values: dict[str, Tensor]) -> None:
        self.keep = validated_keep(values["keep_index"])
        self._max_index = max(self.keep)
        device = self.keep_index.device
        self.keep_index = torch.tensor(self.keep, dtype=torch.long, device=device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return apply_to_stored(self, tensordict)

    @classmethod
    def pomdp(
        cls, env_id: str, kind: str, *, in_keys: Sequence[NestedKey] = (keys.OBSERVATION,)
    ) -> ObservationMask:
        """The "-P" (positions/angles) or "-V" (velocities) preset of ``env_id``."""
        return cls(pomdp_indices(env_id, kind), in_keys=in_keys)

    def _apply_transform(self, obs: Tensor) -> Tensor:
        if obs.shape[-1] <= self._max_index:
            check_keep_dim(self.keep, obs.shape[-1])
        index = self.keep_index
        if index.device != obs.device:
            index = index.to(obs.device)
        return obs.index_select(-1, index)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in observation_spec.keys(True, True):
                observation_spec[key] = mask_spec(observation_spec[key], self.keep)
        return observation_spec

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

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On stored data: copies each key at the root and under ``"next"`` (transition
        data keeps the reward only there)."""
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            for where in stored_keys(tensordict, in_key, "CleanCopy"):
                target = out_key if where == in_key else unravel_key(("next", out_key))
                tensordict.set(target, tensordict.get(where).clone())
        return tensordict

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
