"""The machine a run ran on, recorded in its ``summary.json`` (``"machine"``) and listed per
run by ``python recipes/tables.py <log dir> --machines``: a result bit-exact on one machine
is only statistical on another whose CPU capability or package versions differ
(docs/recipe.md, "What reproduces where")."""

from __future__ import annotations

import json
import platform
from importlib import metadata
from pathlib import Path

import torch

#: The distributions whose versions a run records (what computes or draws its numbers).
PACKAGES = (
    "torch",
    "torchrl",
    "tensordict",
    "gymnasium",
    "pybullet",
    "pybullet-envs-gymnasium",
    "numpy",
)
#: The columns of :func:`machine_table`, after the run's name.
FIELDS = ("cpu_capability", "cpu_model", "threads", *PACKAGES)


def cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; else what ``platform`` says)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine() -> dict[str, str | int]:
    """This process's machine: torch's CPU capability (the kernels it dispatches to), the
    CPU model, torch's thread count and the versions of :data:`PACKAGES`."""
    return {
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_model": cpu_model(),
        "threads": torch.get_num_threads(),
        **{package: _version(package) for package in PACKAGES},
    }


def machine_table(root: Path) -> str:
    """A markdown row per run under ``root`` with a ``summary.json``: the machine it recorded
    (runs written before the record say ``not recorded``)."""
    rows = [
        "| run | " + " | ".join(FIELDS) + " |",
        "|---" * (len(FIELDS) + 1) + "|",
    ]
    for path in sorted(root.rglob("summary.json")):
        recorded = json.loads(path.read_text()).get("machine", {})
        cells = [str(recorded.get(name, "not recorded")) for name in FIELDS]
        rows.append(f"| {path.parent.relative_to(root)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
