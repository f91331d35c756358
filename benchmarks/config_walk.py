"""How the recipe's config travels through the code while a run is built: the walk of
``Trainer(cfg)`` (``preset=pendulum``, one variant), counted in files ("rooms").

    python benchmarks/config_walk.py [--code <worktree>] [--variant cadiff]

A *step* is a call into the project's code (``cadiff_torchrl/``, ``recipes/``) that receives
the config or one of its nodes as an argument; consecutive steps in one file are one *stay*.
Printed: the stays in order, the rooms visited, the *returns* (stays in a room the walk had
already left) and the *climbs* (a step into a file that imports the caller's file: a call
back up the import graph from its caller, e.g. a builder calling the agent it was handed).
"""

from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def _imports(root: Path, rel: str) -> set[str]:
    """The project files that ``rel`` imports (by module name)."""
    tree = ast.parse((root / rel).read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    out = set()
    for name in names:
        path = name.replace(".", "/")
        for candidate in (f"{path}.py", f"{path}/__init__.py"):
            if (root / candidate).is_file():
                out.add(candidate)
    return out


def _imports_from(root: Path) -> bool:
    """Whether this process imports ``recipes`` from ``root``."""
    import recipes

    return Path(recipes.__file__).resolve().parent == root / "recipes"


def walk(root: Path, variant: str) -> list[tuple[str, str, str]]:
    """``(file, function, caller's file)`` of every call that receives the config, in order."""
    from omegaconf import DictConfig

    from recipes.sac_cadiff import Trainer, make_config

    root_str = str(root) + "/"
    steps: list[tuple[str, str, str]] = []

    def tracer(frame, event, arg):
        if event != "call":
            return None
        path = frame.f_code.co_filename
        rel = path[len(root_str) :]
        if not path.startswith(root_str) or rel.split("/")[0] not in ("cadiff_torchrl", "recipes"):
            return None
        code = frame.f_code
        names = code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]
        if any(isinstance(frame.f_locals.get(n), DictConfig) for n in names):
            caller = frame.f_back.f_code.co_filename if frame.f_back else ""
            steps.append((rel, code.co_name, caller[len(root_str) :]))
        return None

    with tempfile.TemporaryDirectory() as log_dir:
        cfg = make_config(
            "pendulum",
            [f"variant={variant}", f"logger.log_dir={log_dir}", "logger.progress_bar=false"],
        )
        sys.setprofile(None)
        sys.settrace(tracer)
        try:
            Trainer(cfg)
        finally:
            sys.settrace(None)
    return steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--code", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--variant", default="cadiff")
    args = parser.parse_args()
    root = args.code.resolve()
    if not _imports_from(root):  # another tree: rerun there, its packages first on the path
        env = {**os.environ, "PYTHONPATH": str(root)}
        argv = [sys.executable, __file__, "--code", str(root), "--variant", args.variant]
        raise SystemExit(subprocess.run(argv, env=env, cwd=root).returncode)
    steps = walk(root, args.variant)
    stays: list[tuple[str, list[str]]] = []
    climbs = 0
    for path, func, caller in steps:
        if caller != path and caller in _imports(root, path):  # the callee imports the caller
            climbs += 1
            func += f" (climb from {caller})"
        if stays and stays[-1][0] == path:
            stays[-1][1].append(func)
            continue
        stays.append((path, [func]))
    seen: set[str] = set()
    returns = 0
    for path, funcs in stays:
        returns += path in seen
        seen.add(path)
        print(f"{path}: {', '.join(funcs)}")
    print(
        f"\n{len(steps)} calls, {len(stays)} stays in {len(seen)} rooms, "
        f"{returns} returns to a room already left, {climbs} climbs back up"
    )


if __name__ == "__main__":
    main()
