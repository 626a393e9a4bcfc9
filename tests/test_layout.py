"""The repository's layering (STYLE.md, README "Layout"): dependencies point down only.

Read from the sources' import statements (any depth, lazy imports in functions too), so a
new upward import fails here rather than in a reader's head."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIRST_PARTY = ("acquisition", "drivers", "processing", "recordings")

# each layer and the first-party packages it may import (itself included)
ALLOWED = {
    "processing": {"processing"},
    "recordings": {"recordings"},
    "drivers/unit": {"drivers.unit", "processing"},
    "drivers/usb_link": {"drivers.usb_link", "drivers.unit"},
    "drivers/sim": {"drivers.sim", "drivers.unit", "processing"},
    "acquisition": {"acquisition", "drivers", "processing", "recordings"},
}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    out |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
    out |= {f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module for a in n.names}
    return {m for m in out if m.split(".")[0] in FIRST_PARTY}


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_a_layer_imports_only_what_lies_below_it(layer):
    allowed = ALLOWED[layer]
    wrong = {}
    for path in sorted((REPO / layer).rglob("*.py")):
        bad = sorted(m for m in imported_modules(path) if not any(m == a or m.startswith(a + ".") for a in allowed))
        if bad:
            wrong[str(path.relative_to(REPO))] = bad
    assert not wrong, wrong


def test_drivers_holds_its_three_jobs_as_subpackages():
    """The unit and its interface, the USB link, the physics simulator; nothing loose."""
    loose = sorted(p.name for p in (REPO / "drivers").glob("*.py") if p.name != "__init__.py")
    assert loose == []
    assert {p.name for p in (REPO / "drivers").iterdir() if (p / "__init__.py").exists()} == {"unit", "usb_link", "sim"}


def test_an_installed_package_holds_every_subpackage():
    """A wheel holds what pyproject's setuptools settings find: every package directory of
    the four layers must be among them (an explicit list once left out drivers.unit)."""
    import tomllib

    from setuptools import find_packages

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    found = set(find_packages(where=str(REPO), include=include))
    on_disk = {".".join(p.parent.relative_to(REPO).parts) for top in FIRST_PARTY for p in (REPO / top).rglob("__init__.py")}
    assert on_disk and on_disk <= found, sorted(on_disk - found)
