"""One transform for the whole perturbation: mask -> clean copies -> observation/reward noise.

The same result as ``Compose(ObservationMask, CleanCopy, GaussianNoise, GaussianNoise)``
(docs/method.md §1) in one TorchRL dispatch per step, which is what
:func:`~cadiff_torchrl.make_env` uses. Noise is drawn from the transform's own stream
(:mod:`cadiff_torchrl.envs.seeding`): the observation's and the reward's noise come from one
generator, in that order, each step.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import unravel_key
from torch import Tensor
from torchrl.data import Composite

from cadiff_torchrl import keys
from cadiff_torchrl.envs.kernels import (
    ConfiguredTransform,
    add_noise,
    as_noise_scale,
    check_keep_dim,
    check_noise_width,
    mask_spec,
    stored_keys,
    unbounded_like,
    validated_keep,
)
from cadiff_torchrl.envs.pomdp import pomdp_indices
from cadiff_torchrl.envs.seeding import RandomStream, RandomTransformMixin

__all__ = ["Perturbation"]

_OBS, _REWARD = keys.OBSERVATION, keys.REWARD
_OBS_CLEAN, _REWARD_CLEAN = keys.OBSERVATION_CLEAN, keys.REWARD_CLEAN


class Perturbation(RandomTransformMixin, ConfiguredTransform):
    """Masks ``"observation"``, keeps clean copies, then adds Gaussian noise to both entries.

    At reset and at every step: ``observation <- observation[..., keep]``;
    ``observation_clean`` (and ``("next", "reward_clean")``) copy the masked observation and
    the reward; ``observation += obs_std * eps`` and ``reward += reward_std * eps'``. Specs:
    the observation box is sliced by the mask, the clean copies keep it, the noisy entries
    become unbounded.

    Args:
        keep: observation indices to keep, or ``None`` for the full observation.
        obs_std: observation noise std, a scalar or one value per kept dimension.
        reward_std: reward noise std (a scalar).
        clean_copies: write ``observation_clean`` / ``("next", "reward_clean")``.
        generator: optional explicit generator (default: the transform's own stream).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> t = Perturbation.pomdp("Pendulum-v1", "P", obs_std=0.1, reward_std=0.1)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), t)
        >>> env.observation_spec["observation"].shape
        torch.Size([2])
    """

    _config_names = ("keep_index", "obs_std", "reward_std")
    keep_index: Tensor
    obs_std: Tensor
    reward_std: Tensor

    def __init__(
        self,
        keep: Sequence[int] | None = None,
        *,
        obs_std: float | Sequence[float] | Tensor = 0.0,
        reward_std: float = 0.0,
        clean_copies: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        stream = RandomStream(generator)
        in_keys, out_keys = [_OBS], [_OBS]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.clean_copies = bool(clean_copies)
        self._stream = stream
        keep_index = torch.tensor(() if keep is None else validated_keep(keep), dtype=torch.long)
        self.register_buffer("keep_index", keep_index)
        self.register_buffer("obs_std", as_noise_scale(obs_std, "obs_std"))
        self.register_buffer("reward_std", as_noise_scale(reward_std, "reward_std"))
        self._refresh()

    @classmethod
    def pomdp(cls, env_id: str, kind: str | None, **kwargs) -> Perturbation:
        """The ``kind`` ("P", "V" or ``None``) task of ``env_id`` with the given noise."""
        keep = None if kind is None else pomdp_indices(env_id, kind)
        return cls(keep, **kwargs)

    def _refresh(self) -> None:
        if self.reward_std.numel() != 1:
            raise ValueError(f"reward_std must be a scalar, got {self.reward_std.tolist()}")
        self.keep = tuple(self.keep_index.tolist()) or None
        self._max_index = max(self.keep) if self.keep else -1
        self._obs_noisy = bool(self.obs_std.any())
        self._reward_noisy = bool(self.reward_std.any())

    def _reconfigure(self, values: dict[str, Tensor]) -> None:
        if "keep_index" in values:
            index = values["keep_index"]
            keep = validated_keep(index) if index.numel() else ()
            self.keep_index = torch.tensor(keep, dtype=torch.long, device=self.keep_index.device)
        for name in ("obs_std", "reward_std"):
            if name in values:
                setattr(self, name, as_noise_scale(values[name], name).to(self.obs_std.device))
        self._refresh()

    def _noise(self, value: Tensor, std: Tensor) -> Tensor:
        gen = self.generator
        eps = torch.randn(value.shape, generator=gen, device=gen.device, dtype=value.dtype)
        return add_noise(value, std, eps)

    def _observation(self, td: TensorDictBase, key=_OBS, clean_key=_OBS_CLEAN) -> None:
        obs = td.get(key)
        if self.keep is not None:
            if obs.shape[-1] <= self._max_index:
                check_keep_dim(self.keep, obs.shape[-1])
            index = self.keep_index
            obs = obs.index_select(
                -1, index if index.device == obs.device else index.to(obs.device)
            )
        if self.clean_copies:
            # the noisy value is a new tensor, so the clean copy may share the masked one
            td.set(clean_key, obs if (self._obs_noisy or self.keep is not None) else obs.clone())
        td.set(key, self._noise(obs, self.obs_std) if self._obs_noisy else obs)

    def _reward(self, td: TensorDictBase, key=_REWARD, clean_key=_REWARD_CLEAN) -> None:
        reward = td.get(key)
        if self.clean_copies:
            td.set(clean_key, reward if self._reward_noisy else reward.clone())
        if self._reward_noisy:
            td.set(key, self._noise(reward, self.reward_std))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        self._observation(tensordict_reset)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        self._observation(next_tensordict)
        self._reward(next_tensordict)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On stored data: the observation at the root and under ``"next"``, the reward where
        it is (under ``"next"`` for transition data)."""
        for where in stored_keys(tensordict, _OBS, "Perturbation"):
            nested = where != _OBS
            self._observation(
                tensordict, where, unravel_key(("next", _OBS_CLEAN)) if nested else _OBS_CLEAN
            )
        for where in stored_keys(tensordict, _REWARD, "Perturbation"):
            nested = where != _REWARD
            self._reward(
                tensordict, where, unravel_key(("next", _REWARD_CLEAN)) if nested else _REWARD_CLEAN
            )
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[_OBS]
        if self.keep is not None:
            spec = mask_spec(spec, self.keep)
        check_noise_width("obs_std", self.obs_std, spec.shape[-1], "the (masked) observation")
        if self.clean_copies:
            observation_spec[_OBS_CLEAN] = spec.clone()
        observation_spec[_OBS] = unbounded_like(spec) if self._obs_noisy else spec
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        spec = reward_spec[_REWARD]
        if self.clean_copies:
            reward_spec[_REWARD_CLEAN] = spec.clone()
        if self._reward_noisy:
            reward_spec[_REWARD] = unbounded_like(spec)
        return reward_spec

    def __repr__(self) -> str:
        return (
            f"Perturbation(keep={list(self.keep) if self.keep else None}, "
            f"obs_std={self.obs_std.tolist()}, reward_std={self.reward_std.tolist()}, "
            f"clean_copies={self.clean_copies})"
        )
