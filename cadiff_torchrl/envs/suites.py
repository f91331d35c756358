"""Tasks under the names researchers already use, and the suites whose ids Gymnasium learns
only once the suite is imported (docs/envs.md, "Tasks by name").

* pomdp-baselines' ids (Ni et al. 2022): ``HopperBLT-P-v0``, ``WalkerBLT-V-v0``,
  ``AntBLT-P-v0``, ``HalfCheetahBLT-V-v0``, ... name a PyBullet task and its mask; they map
  to the PyBullet id and the ``"P"`` / ``"V"`` preset of :mod:`cadiff_torchrl.envs.pomdp`.
* POPGym (Morad et al. 2023, optional extra ``popgym``): ids such as
  ``popgym-PositionOnlyPendulumEasy-v0`` are registered by ``import popgym``; the suite masks
  (and, in its ``Noisy*`` tasks, perturbs) by itself, so nothing is added unless asked.
* PyBullet's ``*BulletEnv-v0`` ids are registered by ``import pybullet_envs_gymnasium``.

Any other Gymnasium suite works the same way once its module is imported (or with
Gymnasium's ``"module:id"`` form, ``"popgym:popgym-..."``).
"""

from __future__ import annotations

import importlib

__all__ = ["NAMED_TASKS", "default_mask", "import_suite", "resolve_task"]

_BULLET = {
    "Hopper": "HopperBulletEnv-v0",
    "Walker": "Walker2DBulletEnv-v0",
    "Ant": "AntBulletEnv-v0",
    "HalfCheetah": "HalfCheetahBulletEnv-v0",
}

#: pomdp-baselines' id -> (PyBullet id, mask kind).
NAMED_TASKS: dict[str, tuple[str, str]] = {
    f"{short}BLT-{kind}-v0": (bullet, kind) for short, bullet in _BULLET.items() for kind in "PV"
}

#: id prefix -> (module that registers the suite's ids, the extra that installs it).
_SUITES = {"popgym-": ("popgym", "popgym")}


def resolve_task(env_id: str, pomdp: str | None) -> tuple[str, str | None]:
    """``(Gymnasium id, mask kind)`` of ``env_id``: a pomdp-baselines id gives its PyBullet
    task and mask (``pomdp`` must then be None or that mask); any other id is returned as is;
    ``pomdp="auto"`` is :func:`default_mask`'s.

    Raises:
        ValueError: a named task with another ``pomdp``, naming both.
    """
    if pomdp == "auto":  # the task's own mask
        pomdp = default_mask(env_id)
    if env_id not in NAMED_TASKS:
        return env_id, pomdp
    gym_id, kind = NAMED_TASKS[env_id]
    if pomdp not in (None, kind):
        raise ValueError(
            f"env_id={env_id!r} is the -{kind} task of {gym_id}: pomdp must be None or "
            f"{kind!r}, got {pomdp!r}"
        )
    return gym_id, kind


def default_mask(env_id: str) -> str | None:
    """The mask a task is run with when none is asked for: a pomdp-baselines id's own
    (``HopperBLT-V-v0``: ``"V"``), none for a suite's task that is already partially observed
    (POPGym's), else ``"P"`` (positions only: the paper's main setting)."""
    if env_id in NAMED_TASKS:
        return NAMED_TASKS[env_id][1]
    if any(env_id.startswith(prefix) for prefix in _SUITES):
        return None
    return "P"


def import_suite(env_id: str) -> None:
    """Import the module that registers ``env_id`` with Gymnasium (PyBullet's always; a
    known suite's by its id's prefix), with an install hint when it is missing."""
    import pybullet_envs_gymnasium  # noqa: F401  (registers the *BulletEnv-v0 ids)

    for prefix, (module, extra) in _SUITES.items():
        if env_id.startswith(prefix):
            try:
                importlib.import_module(module)
            except ImportError as error:
                raise ImportError(
                    f'{env_id} is a {module} task: pip install -e ".[{extra}]" ({error})'
                ) from error
