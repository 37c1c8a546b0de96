"""Import boundaries of DESIGN section 6: agents/ imports nothing of ours but agents/; the simulated vehicle and
the bridge never import each other (two independent sides of one protocol); only the composition root joins them."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COMPOSITION_ROOT = {"sim/cli.py", "sim/launch.py", "sim/agent_main.py", "sim/admin.py"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def test_agents_import_only_agents() -> None:
    for path in _files("agents"):
        assert not _imports(path) & {"sim", "bridge"}, path


def test_bridge_never_imports_sim() -> None:
    for path in _files("bridge"):
        assert "sim" not in _imports(path), path


def test_sim_never_imports_bridge_outside_the_composition_root() -> None:
    for path in _files("sim"):
        if str(path.relative_to(ROOT)) in COMPOSITION_ROOT:
            continue
        assert "bridge" not in _imports(path), path


def test_only_the_bus_imports_zenoh_and_only_the_wire_imports_msgpack_in_agents() -> None:
    for path in _files("agents"):
        imports = _imports(path)
        if "zenoh" in imports:
            assert path.name == "bus.py", path
        if "msgpack" in imports:
            assert path.name == "wire.py", path
