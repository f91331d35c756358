"""The tree's own rules: no file of the library or the recipes over 400 lines, no script
that edits ``sys.path`` (scripts import the installed packages), and no mutation of
``tests/mutations.py`` whose snippet has gone from its file."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_no_library_or_recipe_file_is_over_400_lines():
    long = {
        str(p.relative_to(ROOT)): n
        for folder in ("cadiff_torchrl", "recipes")
        for p in (ROOT / folder).rglob("*.py")
        if (n := p.read_text().count("\n")) > 400
    }
    assert not long, long


def test_no_script_edits_sys_path():
    edits = [
        str(p.relative_to(ROOT))
        for folder in ("cadiff_torchrl", "recipes", "benchmarks", "tests")
        for p in (ROOT / folder).rglob("*.py")
        if "sys.path.insert" in p.read_text() and p.name != "test_layout.py"
    ]
    assert not edits, edits


def test_every_mutation_finds_its_snippet_once():
    """A refactor that rewrites a mutated line must rewrite the mutation too: otherwise
    ``python tests/mutations.py`` stops at it and the mechanism goes unguarded."""
    spec = importlib.util.spec_from_file_location("mutations", ROOT / "tests" / "mutations.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    stale = [
        name
        for name, (path, old, _, _) in module.MUTATIONS.items()
        if (ROOT / path).read_text().count(old) != 1
    ]
    assert not stale, stale
