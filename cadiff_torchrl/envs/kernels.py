"""What the separate perturbation transforms (:mod:`cadiff_torchrl.envs.transforms`) and the
fused :class:`~cadiff_torchrl.envs.perturbation.Perturbation` share: the checks of their
arguments, the noise kernel, the mask and spec maps, and the walk over stored data (a
replay buffer's transform acts on each key at the root and under ``"next"``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.data import Bounded, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

__all__ = [
    "ConfiguredTransform",
    "add_noise",
    "apply_to_stored",
    "as_noise_scale",
    "check_keep_dim",
    "check_noise_width",
    "forget_specs",
    "map_present",
    "mask_spec",
    "stored_keys",
    "stored_locations",
    "unbounded_like",
    "validated_keep",
]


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


def map_present(td: TensorDictBase, in_keys: Sequence[NestedKey], fn) -> TensorDictBase:
    """Applies ``fn`` in place to each of ``in_keys`` that ``td`` holds."""
    for key in in_keys:
        value = td.get(key, default=None)
        if value is not None:
            td.set(key, fn(value))
    return td


def stored_keys(td: TensorDictBase, key: NestedKey, owner: str) -> list[NestedKey]:
    """Where ``key`` lives in stored data: at the root and/or under ``"next"``.

    Transition data keeps the reward only under ``"next"``; a key in neither place is an
    error that names the transform and the key.
    """
    found = [k for k in (key, unravel_key(("next", key))) if k in td.keys(True, True)]
    if not found:
        raise KeyError(
            f"{owner}: {key!r} is neither at the root nor under 'next' of the data "
            f"(keys: {sorted(map(str, td.keys(True, True)))})"
        )
    return found


def stored_locations(
    td: TensorDictBase, in_keys: Sequence[NestedKey], owner: str
) -> list[NestedKey]:
    """Each entry ``in_keys`` name in stored data, once: ``"observation"`` at the root and
    under ``"next"``, and an explicit ``("next", "observation")`` (the way TorchRL users list
    a replay-buffer transform's keys) only where it is, not twice."""
    found: list[NestedKey] = []
    for key in in_keys:
        for where in stored_keys(td, key, owner):
            if unravel_key(where) not in found:
                found.append(unravel_key(where))
    return found


def apply_to_stored(transform: Transform, td: TensorDictBase) -> TensorDictBase:
    """``transform._apply_transform`` on each of its in_keys at the root and under "next"
    (each stored entry once)."""
    for where in stored_locations(td, transform.in_keys, type(transform).__name__):
        td.set(where, transform._apply_transform(td.get(where)))
    return td


def forget_specs(transform: Transform) -> None:
    """Drops the specs cached by ``transform``'s env, so that they follow a reconfiguration."""
    transform.empty_cache()
    try:
        env = transform.container
    except AttributeError:  # not attached to an env
        return
    if env is not None:
        env.empty_cache()


class ConfiguredTransform(Transform):
    """Keeps configuration buffers in ``state_dict`` and applies them, whole, on load.

    Subclasses list the buffer names in ``_config_names`` and apply loaded values in
    :meth:`_reconfigure` (validated like constructor arguments). Entries absent from the
    loaded dict keep their built value: ``EnvCreator`` shares only tensordicts and
    TorchRL's ``ParallelEnv`` loads without ``strict``.
    """

    _config_names: tuple[str, ...] = ()

    def _reconfigure(self, values: dict[str, Tensor]) -> None:
        raise NotImplementedError

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
    ) -> None:
        names = {prefix + name: name for name in self._config_names}
        loaded = {name: state_dict[key] for key, name in names.items() if key in state_dict}
        rest = {k: v for k, v in state_dict.items() if k not in names}
        own_missing: list[str] = []
        super()._load_from_state_dict(
            rest, prefix, local_metadata, strict, own_missing, unexpected_keys, errors
        )
        missing_keys.extend(k for k in own_missing if k not in names)
        if loaded:
            self._reconfigure(loaded)
            forget_specs(self)


def unbounded_like(spec: TensorSpec) -> TensorSpec:
    """Additive noise leaves any box: the perturbed entry is unbounded, same shape/dtype."""
    return Unbounded(shape=spec.shape, device=spec.device, dtype=spec.dtype)


def validated_keep(keep: Sequence[int] | Tensor) -> tuple[int, ...]:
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


def check_keep_dim(keep: Sequence[int], dim: int) -> None:
    """Raises if an index of ``keep`` is out of range for an observation of width ``dim``."""
    if max(keep) >= dim:
        raise ValueError(
            f"keep={list(keep)} has an index out of range for an observation of "
            f"dimension {dim} (valid: 0..{dim - 1})"
        )


def mask_spec(spec: TensorSpec, keep: Sequence[int]) -> TensorSpec:
    """``spec`` restricted to the ``keep`` indices of its last dim; box bounds are sliced."""
    check_keep_dim(keep, spec.shape[-1])
    shape = (*spec.shape[:-1], len(keep))
    idx = list(keep)
    if isinstance(spec, Bounded):
        return Bounded(
            low=spec.space.low[..., idx],
            high=spec.space.high[..., idx],
            shape=shape,
            device=spec.device,
            dtype=spec.dtype,
        )
    return Unbounded(shape=shape, device=spec.device, dtype=spec.dtype)


def check_noise_width(name: str, scale: Tensor, width: int, where: str = "the observation") -> None:
    """Raises naming ``name`` unless ``scale`` is a scalar or has one value per dimension of
    ``where`` (last dimension ``width``)."""
    if scale.numel() > 1 and scale.numel() != width:
        raise ValueError(
            f"{name} has {scale.numel()} entries but {where} has last dimension {width}; "
            "pass a scalar or one value per dimension"
        )


def add_noise(value: Tensor, scale: Tensor, eps: Tensor) -> Tensor:
    """``value + scale * eps`` in one kernel, ``eps`` and ``scale`` moved to ``value``'s
    device if drawn elsewhere (a generator's device)."""
    if eps.device != value.device:
        eps = eps.to(value.device)
    if scale.device != value.device:
        scale = scale.to(value.device)
    return torch.addcmul(value, scale, eps)
