"""POMDP presets: which observation indices the "-P" and "-V" tasks keep (docs/method.md §1).

PyBullet indices come from pomdp-baselines (Ni et al. 2022); the MuJoCo v5 ones from
Gymnasium's documented observation layout. The PyBullet locomotion observation is
``[z - z0, sin(angle_to_target), cos(angle_to_target), 0.3*vx, vy, vz, roll, pitch]``,
then each joint's (position, velocity) interleaved, then foot contacts.
"""

from __future__ import annotations

from typing import Literal

PomdpKind = Literal["P", "V"]

#: ``env_id -> (obs_dim, {"P": positions/angles, "V": velocities})``.
POMDP_PRESETS: dict[str, tuple[int, dict[str, tuple[int, ...]]]] = {
    "HopperBulletEnv-v0": (
        15,
        {"P": (0, 1, 2, 6, 7, 8, 10, 12, 14), "V": (3, 4, 5, 9, 11, 13)},
    ),
    "Walker2DBulletEnv-v0": (
        22,
        {
            "P": (0, 1, 2, 6, 7, 8, 10, 12, 14, 16, 18, 20, 21),
            "V": (3, 4, 5, 9, 11, 13, 15, 17, 19),
        },
    ),
    "AntBulletEnv-v0": (
        28,
        {
            "P": (0, 1, 2, 6, 7, 8, 10, 12, 14, 16, 18, 20, 22, 24, 25, 26, 27),
            "V": (3, 4, 5, 9, 11, 13, 15, 17, 19, 21, 23),
        },
    ),
    "HalfCheetahBulletEnv-v0": (
        26,
        {
            "P": (0, 1, 2, 6, 7, 8, 10, 12, 14, 16, 18, 20, 21, 22, 23, 24, 25),
            "V": (3, 4, 5, 9, 11, 13, 15, 17, 19),
        },
    ),
    "Pendulum-v1": (3, {"P": (0, 1), "V": (2,)}),
}


def _mujoco_preset(positions: int, velocities: int, other: int = 0):
    """A Gymnasium MuJoCo v5 layout ``[qpos[k:], qvel, other]``: P = qpos, V = qvel."""
    p = tuple(range(positions))
    v = tuple(range(positions, positions + velocities))
    return positions + velocities + other, {"P": p, "V": v}


#: Gymnasium's MuJoCo v5 locomotion tasks with their default observation (the x, and for
#: Ant the y, position excluded; Hopper and Walker2d clip velocities to +-10). Ant-v5's
#: last 78 entries are contact forces (``cfrc_ext``): neither a position nor a velocity,
#: so both presets drop them (:data:`NEITHER_P_NOR_V`).
MUJOCO_PRESETS: dict[str, tuple[int, dict[str, tuple[int, ...]]]] = {
    "Hopper-v5": _mujoco_preset(5, 6),
    "Walker2d-v5": _mujoco_preset(8, 9),
    "HalfCheetah-v5": _mujoco_preset(8, 9),
    "Ant-v5": _mujoco_preset(13, 14, other=78),
}
POMDP_PRESETS.update(MUJOCO_PRESETS)

#: Observation entries that neither preset keeps.
NEITHER_P_NOR_V: dict[str, tuple[int, ...]] = {"Ant-v5": tuple(range(27, 105))}


def pomdp_indices(env_id: str, kind: str) -> tuple[int, ...]:
    """Observation indices kept by the ``kind`` ("P" or "V") task of ``env_id``.

    Raises:
        ValueError: if ``env_id`` has no preset (the message lists the supported ones)
            or ``kind`` is not "P" or "V".
    """
    if env_id not in POMDP_PRESETS:
        raise ValueError(
            f"env_id={env_id!r} has no POMDP preset; supported: {sorted(POMDP_PRESETS)}"
        )
    if kind not in ("P", "V"):
        raise ValueError(f"pomdp kind must be 'P' or 'V', got {kind!r}")
    return POMDP_PRESETS[env_id][1][kind]
