"""The resilience package's structure: ``import sim.resilience`` imports nothing (callers import the module they
use), no import cycle runs through its modules or through ``sim/results/figures.py`` and
``sim/results/runlog.py``, and the report's modules do not need the solver (re-drawing a finished run's report
must not build or load CasADi)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "sim" / "resilience"
NEIGHBOURS = ("sim/results/figures.py", "sim/results/runlog.py")


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _runtime_imports(path: Path) -> set[str]:
    """Modules imported when the file runs (also inside functions); ``if TYPE_CHECKING:`` blocks do not run."""
    names: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            # ``from sim.resilience import engine`` imports the submodule sim.resilience.engine.
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    return names


def _graph() -> dict[str, set[str]]:
    files = sorted(PACKAGE.glob("*.py")) + [ROOT / name for name in NEIGHBOURS]
    modules = {_module(p): p for p in files}
    return {name: _runtime_imports(path) & (set(modules) - {name}) for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a path that ends where it starts, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def walk(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return [*path[path.index(target):], target]
            if target not in state and (found := walk(target, [*path, target])):
                return found
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := walk(node, [node])):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycle_in_the_package_or_with_the_run_report() -> None:
    graph = _graph()
    assert len([m for m in graph if m.startswith("sim.resilience.")]) >= 8  # the package was read
    assert _cycle(graph) is None


def test_importing_the_package_imports_none_of_its_modules() -> None:
    code = ("import sys, sim.resilience; "
            "print(sorted(m for m in sys.modules if m.startswith('sim.resilience.') or m in ('numpy', 'casadi')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_report_modules_do_not_import_the_solver() -> None:
    code = ("import sys, sim.resilience.report, sim.resilience.results; "
            "print('casadi' in sys.modules, 'agents.follower_core' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
