"""The tree's own rules: no file of the library or the recipes over 400 lines, and no script
that edits ``sys.path`` (scripts import the installed packages)."""

from __future__ import annotations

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
