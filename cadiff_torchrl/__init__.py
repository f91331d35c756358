"""cadiff_torchrl: CaDiff as TorchRL building blocks.

The public API lives here; sub-packages hold no re-export lists.
"""

from __future__ import annotations

from cadiff_torchrl import keys

# --- envs (issue 2) ---
from cadiff_torchrl.envs.factory import make_env
from cadiff_torchrl.envs.pomdp import POMDP_PRESETS
from cadiff_torchrl.envs.transforms import (
    CleanCopy,
    GaussianNoise,
    ObservationDropout,
    ObservationMask,
    UniformNoise,
)
# --- diffusion (issue 3) ---
# --- bisimulation (issue 4) ---

__all__ = ["keys"]
