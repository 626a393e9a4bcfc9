"""The repository's layering (README "Layout"): dependencies point down only.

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

# inside acquisition/, its rooms from the bottom up: each may import the rooms below it
ACQUISITION_ROOMS = ("config", "runtime", "session", "nodes", "tools")
ACQUISITION_TOP = ("acquire", "demo", "cli")  # orchestration and the command, in this order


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


def acquisition_layer(module: str) -> int:
    """The floor of an acquisition module (``acquisition.nodes.view_node`` -> 3)."""
    parts = module.split(".")
    floors = ACQUISITION_ROOMS + ACQUISITION_TOP
    return floors.index(parts[1]) if len(parts) > 1 and parts[1] in floors else -1


@pytest.mark.parametrize("room", ACQUISITION_ROOMS + ACQUISITION_TOP)
def test_an_acquisition_room_imports_only_the_rooms_below_it(room):
    """config < runtime < session < nodes < tools < acquire < demo < cli: a node never
    imports a tool, the runtime never a node."""
    folder = REPO / "acquisition" / room
    paths = sorted(folder.rglob("*.py")) if folder.is_dir() else [folder.with_suffix(".py")]
    floor = acquisition_layer(f"acquisition.{room}")
    wrong = {}
    for path in paths:
        up = sorted(m for m in imported_modules(path) if m.startswith("acquisition.") and acquisition_layer(m) > floor)
        if up:
            wrong[str(path.relative_to(REPO))] = up
    assert not wrong, wrong


def test_acquisition_holds_its_jobs_as_rooms():
    """Nothing beside the rooms but orchestration (a package), the demo and the command (a package)."""
    loose = sorted(p.stem for p in (REPO / "acquisition").glob("*.py") if p.name != "__init__.py")
    assert loose == ["demo"]
    rooms = {p.name for p in (REPO / "acquisition").iterdir() if (p / "__init__.py").exists()}
    assert rooms == set(ACQUISITION_ROOMS) | {"acquire", "cli", "configs"}  # configs: the shipped config files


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


MAX_MODULE_LINES = 400  # in acquisition/: a module a newcomer reads in one sitting
MAX_FUNCTION_LINES = 60  # of code: docstrings, comments and blank lines aside


def _is_kernel(fn: ast.FunctionDef) -> bool:
    """A numba kernel (``@nb.njit``, ``@cuda.jit``, ...): its loops stay whole, for speed."""
    names = {getattr(d.func if isinstance(d, ast.Call) else d, "attr", None) or getattr(d.func if isinstance(d, ast.Call) else d, "id", None) for d in fn.decorator_list}
    return bool(names & {"njit", "jit", "vectorize", "guvectorize"})


def function_code_lines(fn: ast.FunctionDef, lines: list[str]) -> int:
    body = fn.body[1:] if isinstance(fn.body[0], ast.Expr) and isinstance(getattr(fn.body[0], "value", None), ast.Constant) else fn.body
    spanned = {n for stmt in body for n in range(stmt.lineno, stmt.end_lineno + 1)}
    return sum(1 for n in spanned if lines[n - 1].strip() and not lines[n - 1].lstrip().startswith("#"))


def test_no_acquisition_module_outgrows_a_sitting():
    long = {str(p.relative_to(REPO)): n for p in sorted((REPO / "acquisition").rglob("*.py")) if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, long


def test_no_function_outgrows_a_screen():
    long = {}
    for top in FIRST_PARTY:
        for path in sorted((REPO / top).rglob("*.py")):
            text = path.read_text()
            for fn in ast.walk(ast.parse(text)):
                if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_kernel(fn):
                    n = function_code_lines(fn, text.splitlines())
                    if n > MAX_FUNCTION_LINES:
                        long[f"{path.relative_to(REPO)}:{fn.name}"] = n
    assert not long, long
