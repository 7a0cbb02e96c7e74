"""Imports point down the layers, as docs/architecture.md draws them, and nothing imports in a circle.

Every ``import`` in pfd's source counts, those inside functions and under ``TYPE_CHECKING`` too: a lazy
import is still a dependency, and the robot's runtime must not reach the simulator by any path.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PFD = Path(__file__).resolve().parents[1] / "pfd"

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", ("pfd", "pfd.core", "pfd.geometry", "pfd.errors", "pfd.timeline", "pfd.config", "pfd.log", "pfd.extras",
              "pfd.cli_numbers", "pfd.terminal_text", "pfd.output_paths", "pfd.allocator")),
    ("algorithms", ("pfd.perception", "pfd.control", "pfd.navigation", "pfd.pipeline")),
    ("formats", ("pfd.formats", "pfd.pipeline_setup")),
    ("drivers", ("pfd.drivers",)),
    ("daemon", ("pfd.daemon",)),
    ("tools", ("pfd.sim_drivers", "pfd.evaluation")),
    ("front", ("pfd.diag", "pfd.cli")),
)  # fmt: skip
"""From the bottom up: a module may import its own layer and those below it, never one above."""

RUNTIME_ONLY = ("asyncio", "threading", "multiprocessing", "concurrent", "socket", "serial", "subprocess", "time")
"""What algorithms never import: they take time as an argument and do no I/O of their own."""


def _module(path: Path) -> str:
    parts = path.relative_to(PFD.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    """Whether ``name`` is one of pfd's modules (Python or compiled Cython), not a name inside one."""
    where = PFD.parent.joinpath(*name.split("."))
    return where.with_suffix(".py").exists() or where.with_suffix(".pyx").exists() or (where / "__init__.py").exists()


def _imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:  # `from pfd.x import module` depends on the module, `import name` on pfd.x
                sub = f"{node.module}.{alias.name}"
                found.add(sub if _is_module(sub) else node.module)
    return found


def _layer(module: str) -> int:
    best, rank = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    return rank


SOURCES = {_module(p): p for p in sorted(PFD.rglob("*.py"))}
GRAPH = {m: {i for i in _imports(p) if i in SOURCES} for m, p in SOURCES.items()}


def test_every_module_has_a_layer() -> None:
    assert [m for m in SOURCES if _layer(m) < 0] == []


@pytest.mark.parametrize("module", sorted(SOURCES))
def test_imports_point_down(module: str) -> None:
    up = sorted(f"{dep} ({LAYERS[_layer(dep)][0]})" for dep in GRAPH[module] if _layer(dep) > _layer(module))
    assert up == [], f"{module} ({LAYERS[_layer(module)][0]}) imports upward"


@pytest.mark.parametrize("module", sorted(m for m in SOURCES if LAYERS[_layer(m)][0] in ("core", "algorithms")))
def test_algorithms_and_below_do_no_runtime_work(module: str) -> None:
    banned = {i.partition(".")[0] for i in _imports(SOURCES[module])} & set(RUNTIME_ONLY)
    assert banned == set()


def test_no_import_circles() -> None:
    """Tarjan's strongly connected components over every import: each must be a single module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(m: str) -> None:
        index[m] = low[m] = len(index)
        stack.append(m)
        for dep in GRAPH[m]:
            if dep == m or dep not in SOURCES:
                continue
            if dep not in index:
                visit(dep)
                low[m] = min(low[m], low[dep])
            elif dep in stack:
                low[m] = min(low[m], index[dep])
        if low[m] == index[m]:
            component = []
            while True:
                top = stack.pop()
                component.append(top)
                if top == m:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for m in SOURCES:
        if m not in index:
            visit(m)
    assert circles == []


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    """The walker itself: a planted `from pfd.daemon...` in an algorithm module is found."""
    planted = tmp_path / "planted.py"
    planted.write_text("def f():\n    from pfd.daemon.loop import ControlLoop\n")
    assert "pfd.daemon.loop" in _imports(planted) and _layer("pfd.daemon.loop") > _layer("pfd.control.pan")
