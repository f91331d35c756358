"""Shared fixtures: small, real environments."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_global_rng():
    # Tests (not the library) seed the global RNG, so random policies are repeatable.
    torch.manual_seed(0)
    yield
