"""The one finiteness check at module boundaries (NaN or inf must never spread silently)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["check_finite"]


def check_finite(name: str, t: Tensor) -> None:
    """Raise ``ValueError`` naming ``name`` if ``t`` holds NaN or inf.

    Inside ``torch.compile`` the check is skipped: it reads a value (a graph break on every
    call, and a device sync on CUDA). Compiled training still stops on NaN: the recipe checks
    every loss outside the compiled region.
    """
    if torch.compiler.is_compiling():
        return
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf values; expected finite values.")
