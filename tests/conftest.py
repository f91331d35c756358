"""Shared test setup: seeded global RNG, and the repository root importable (for ``recipes``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@pytest.fixture(autouse=True)
def _seed_global_rng():
    # Tests (not the library) seed the global RNG, so random policies are repeatable.
    torch.manual_seed(0)
    yield
