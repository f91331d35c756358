"""Shared test setup: a seeded global RNG. The packages (``cadiff_torchrl``, ``recipes``,
``benchmarks``) are the installed ones; ``python -m pytest`` from a checkout's root imports
that checkout's (the mutations' copies rely on it)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_global_rng():
    # Tests (not the library) seed the global RNG, so random policies are repeatable.
    torch.manual_seed(0)
    yield
