"""The package's imports run one way (README, "Map of the code"): read with ``ast``, not by importing.

Every ``import`` and ``from ... import`` inside ``app/`` counts, the ones under ``if TYPE_CHECKING:``
and inside functions included: a type-only or a late import still ties two modules together.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

APP = Path(__file__).resolve().parents[1] / "app"

#: The layers from the bottom up. A module may import its own layer or one below, never one above.
#: Each entry is a module or a package prefix; the longest matching prefix names a module's layer.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("app.errors", "app.resources", "app.linalg"),
    ("app.robot",),
    ("app.kinematics",),
    ("app.trajectory",),
    ("app.cmp",),
    ("app.control",),
    ("app.sim",),
    ("app.rig",),
    ("app.learning", "app.family"),
    ("app.experiment", "app.warmup"),
    ("app.report", "app.grid", "app.sweep", "app.offline", "app.bench"),
    ("app.server",),
    ("app.cli",),
    ("app.__main__",),
)
#: Package faces that only re-export their own modules.
FACES = ("app",)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(APP.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """The app modules one file imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join([*base, node.module] if node.module else base)
            else:
                stem = node.module or ""
            found.add(stem)
            # ``from app.control import laws`` imports the module app.control.laws
            found.update(f"{stem}.{alias.name}" for alias in node.names)
    return {name for name in found if name == "app" or name.startswith("app.")}


def all_modules() -> dict[str, set[str]]:
    files = {module_name(p): p for p in APP.rglob("*.py") if "__pycache__" not in p.parts}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        # keep the names that are modules (``from app.control import Controller`` names a class)
        graph[name] = {m for m in imported_modules(path) if m in files and m != name}
    return graph


def layer_of(module: str) -> int:
    best, best_len = -1, -1
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = rank, len(prefix)
    return best


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, as a list of modules, or None (depth-first search, colouring the nodes)."""
    colour: dict[str, int] = dict.fromkeys(graph, 0)
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt in FACES or node in FACES:
                continue
            if colour[nxt] == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if colour[nxt] == 0 and (cycle := visit(nxt)) is not None:
                return cycle
        stack.pop()
        colour[node] = 2
        return None

    for start in sorted(graph):
        if colour[start] == 0 and (cycle := visit(start)) is not None:
            return cycle
    return None


def test_the_reader_sees_type_only_and_relative_imports(tmp_path: Path) -> None:
    """The reader itself: an import under TYPE_CHECKING and a relative one are both found."""
    pkg = tmp_path / "app" / "pkg"
    pkg.mkdir(parents=True)
    src = pkg / "mod.py"
    src.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from app.robot import Robot\n"
        "from . import sibling\nfrom ..cmp import store\n",
        encoding="utf-8",
    )
    global APP
    saved, APP = APP, tmp_path / "app"
    try:
        found = imported_modules(src)
    finally:
        APP = saved
    assert {"app.robot", "app.pkg.sibling", "app.cmp.store"} <= found
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_every_module_has_a_layer() -> None:
    unplaced = sorted(m for m in all_modules() if m not in FACES and layer_of(m) < 0)
    assert not unplaced, f"add these modules to LAYERS in {Path(__file__).name}: {unplaced}"


def test_no_import_cycles() -> None:
    cycle = find_cycle(all_modules())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@functools.cache
def package_graph() -> dict[str, set[str]]:
    """all_modules() of the package, read once for the module's tests (each parse of every file took 0.5 s,
    once per parametrized case)."""
    return all_modules()


@pytest.mark.parametrize("module", sorted(package_graph()))
def test_no_module_imports_a_layer_above_its_own(module: str) -> None:
    if module in FACES:
        return
    graph = package_graph()
    upward = sorted(m for m in graph[module] if m not in FACES and layer_of(m) > layer_of(module))
    assert not upward, f"{module} (layer {layer_of(module)}) imports upward: " + ", ".join(
        f"{m} (layer {layer_of(m)})" for m in upward
    )
