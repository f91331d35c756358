"""Random streams of the perturbation transforms, and ``set_seed`` that reaches them.

TorchRL's ``TransformedEnv.set_seed`` seeds only the base env. Every random transform of
this package (noise, dropout, the fused :class:`~cadiff_torchrl.envs.perturbation.Perturbation`)
owns a private ``torch.Generator`` instead of drawing from the global RNG:

- until it is seeded, the generator is seeded from OS entropy, afresh in every process
  that draws (a forked ``ParallelEnv`` worker inherits the parent's memory, not its stream);
- ``transform.set_seed(s)`` makes it deterministic;
- :func:`seed_transforms` seeds every random transform of an env from one seed, each on
  its own stream, and :class:`PerturbedEnv` (what :func:`~cadiff_torchrl.make_env` returns)
  calls it from ``set_seed``, so ``ParallelEnv.set_seed`` gives each worker its own seed.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, Transform

__all__ = ["PerturbedEnv", "RandomStream", "RandomTransformMixin", "derive_seed", "seed_transforms"]


def derive_seed(seed: int, *path: int, bits: int = 63) -> int:
    """A ``bits``-bit seed (63 or 31) for one stream, mixed with ``numpy.random.SeedSequence``.

    Nearby seeds and stream indices give unrelated seeds, unlike ``seed + i``; 31 bits is
    what an env's ``set_seed`` takes everywhere (Gymnasium, PyBullet).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if bits not in (31, 63):
        raise ValueError(f"bits must be 31 or 63, got {bits!r}")
    sequence = np.random.SeedSequence([int(seed) % 2**64, *path])
    if bits == 31:
        return int(sequence.generate_state(1)[0]) & 0x7FFFFFFF
    return int(sequence.generate_state(1, np.uint64)[0]) & ((1 << 63) - 1)


class RandomStream:
    """A private generator: OS-seeded per process until ``set_seed``, deterministic after.

    Args:
        generator: an explicit generator to use as is (its owner seeds it), or ``None``.
    """

    def __init__(self, generator: torch.Generator | None = None) -> None:
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        self._generator = generator
        self._seeded = generator is not None
        self._pid = os.getpid()

    @property
    def generator(self) -> torch.Generator:
        if self._generator is None or (not self._seeded and self._pid != os.getpid()):
            self._generator = torch.Generator()
            self._generator.seed()  # OS entropy, drawn in this process
            self._pid = os.getpid()
        return self._generator

    def set_seed(self, seed: int | None) -> None:
        """Seeds the stream with ``seed`` (an int), or afresh from OS entropy (``None``)."""
        if seed is None:
            self._generator, self._seeded = None, False
            return
        gen = torch.Generator()
        gen.manual_seed(derive_seed(seed))
        self._generator, self._seeded = gen, True


class RandomTransformMixin:
    """What a random transform exposes of its :class:`RandomStream` (``self._stream``)."""

    _stream: RandomStream

    @property
    def generator(self) -> torch.Generator:
        return self._stream.generator

    def set_seed(self, seed: int | None) -> None:
        """Seeds this transform's stream (``None``: afresh from OS entropy)."""
        self._stream.set_seed(seed)


def _random_transforms(env: EnvBase) -> list[Transform]:
    """The transforms of ``env`` (nested ``TransformedEnv`` / ``Compose`` too) with a stream."""
    found: list[Transform] = []

    def visit(transform: Transform) -> None:
        if isinstance(transform, Compose):
            for t in transform.transforms:
                visit(t)
        elif isinstance(transform, RandomTransformMixin):
            found.append(transform)

    while isinstance(env, TransformedEnv):
        visit(env.transform)
        env = env.base_env
    return found


def seed_transforms(env: EnvBase, seed: int | None) -> int:
    """Seeds every random transform of ``env`` from ``seed``, each on its own stream.

    For envs built by hand with ``TransformedEnv``: call it after ``env.set_seed(seed)``
    (or build the env as :class:`PerturbedEnv`, whose ``set_seed`` does both). Returns the
    number of transforms seeded. ``seed=None`` reseeds them from OS entropy.
    """
    transforms = _random_transforms(env)
    for index, transform in enumerate(transforms):
        transform.set_seed(None if seed is None else derive_seed(seed, index))
    return len(transforms)


class PerturbedEnv(TransformedEnv):
    """A ``TransformedEnv`` whose ``set_seed`` also seeds its random transforms.

    ``env.set_seed(s)`` twice gives identical perturbed rollouts; inside a ``ParallelEnv``
    each worker receives its own seed from TorchRL, so workers never share a stream.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> from cadiff_torchrl import GaussianNoise
        >>> env = PerturbedEnv(GymEnv("Pendulum-v1"), GaussianNoise(0.1))
        >>> _ = env.set_seed(3)
    """

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        next_seed = super().set_seed(seed, static_seed=static_seed)
        seed_transforms(self, seed)
        return next_seed
