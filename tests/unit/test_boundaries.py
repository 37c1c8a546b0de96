"""Import boundaries, as folder rules (docs/architecture.md, "Which way imports point").

- ``agents/**`` imports nothing of ours but ``agents``; in it only the bus imports zenoh, only the wire msgpack.
- ``bridge/**`` never imports ``sim``.
- ``sim/cli/**`` is the composition root: it may import anything, and nothing imports ``sim.cli``.
- ``sim/vehicle/**`` imports neither ``agents`` nor ``bridge``: the simulated vehicle and the bridge are the two
  sides of one protocol, written independently, so a shared bug in frames or thrust cannot cancel out.
- No other ``sim/**`` imports ``bridge``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CODE = ("agents", "bridge", "sim", "bench", "tests")


def _imported_modules(path: Path) -> set[str]:
    """Every absolute module an import statement of ``path`` names (``from a.b import c`` gives a.b and a.b.c)."""
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _top_levels(path: Path) -> set[str]:
    return {name.split(".")[0] for name in _imported_modules(path)}


def _files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def _relative(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_agents_import_only_agents() -> None:
    for path in _files("agents"):
        assert not _top_levels(path) & {"sim", "bridge"}, path


def test_bridge_never_imports_sim() -> None:
    for path in _files("bridge"):
        assert "sim" not in _top_levels(path), path


def test_the_simulated_vehicle_imports_neither_agents_nor_bridge() -> None:
    files = _files("sim/vehicle")
    if not files:
        pytest.skip("no sim/vehicle/ package in this tree")
    for path in files:
        assert not _top_levels(path) & {"agents", "bridge"}, path


def test_only_the_composition_root_of_sim_imports_bridge() -> None:
    for path in _files("sim"):
        if _relative(path).startswith("sim/cli/"):
            continue
        assert "bridge" not in _top_levels(path), path


def test_nothing_imports_the_composition_root() -> None:
    # Tests and benchmarks start commands as processes (`python -m sim.cli ...`) or call them the same way.
    for folder in ("agents", "bridge", "sim"):
        for path in _files(folder):
            if _relative(path).startswith("sim/cli/"):
                continue
            offending = {m for m in _imported_modules(path) if m == "sim.cli" or m.startswith("sim.cli.")}
            assert not offending, (path, offending)


def test_only_the_bus_imports_zenoh_and_only_the_wire_imports_msgpack_in_agents() -> None:
    for path in _files("agents"):
        imports = _top_levels(path)
        if "zenoh" in imports:
            assert path.name == "bus.py", path
        if "msgpack" in imports:
            assert path.name == "wire.py", path


def test_the_folder_rules_see_imports_inside_functions(tmp_path: Path) -> None:
    # The rules read every import statement, not only the module's top: a function-local import counts.
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from sim.cli.up import Launcher\n    import bridge.link\n")
    assert {"sim.cli.up", "sim.cli.up.Launcher", "bridge.link"} <= _imported_modules(probe)


def _module_name(path: Path, root: Path) -> str:
    name = ".".join(path.relative_to(root).with_suffix("").parts)
    return name.removesuffix(".__init__")


def import_cycles(paths: list[Path], root: Path = ROOT) -> list[list[str]]:
    """The import circles among ``paths``' modules (Tarjan's strongly connected components of the graph of every
    import statement, those under ``if TYPE_CHECKING:`` included: a circle hidden there is still one)."""
    modules = {_module_name(p, root): p for p in paths}
    graph = {m: sorted(n for n in _imported_modules(p) if n in modules and n != m) for m, p in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for module in modules:
        if module not in index:
            visit(module)
    return cycles


def test_no_production_module_imports_itself_back() -> None:
    paths = [p for folder in ("agents", "bridge", "sim") for p in _files(folder)]
    assert len(paths) > 100
    assert import_cycles(paths) == []


def test_the_circle_finder_finds_one_behind_type_checking(tmp_path: Path) -> None:
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from pkg.b import B\n")
    (package / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import A\n")
    (package / "c.py").write_text("import pkg.a\n")
    assert import_cycles(sorted(package.glob("*.py")), tmp_path) == [["pkg.a", "pkg.b"]]
