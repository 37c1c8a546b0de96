"""No production module over 600 lines and no class over 400 (issue 20): past that a module or class does
several jobs (the launcher's was 435 lines of planning, supervision, restart policy and reporting)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PRODUCTION = ("agents", "bridge", "sim")
MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 400
OVER_FOR_NOW = {"bridge/link.py:MavlinkVehicleLink"}
"""Known to be over and being split elsewhere (issue 20); nothing may join it."""


def _sizes() -> tuple[dict[str, int], dict[str, int]]:
    modules, classes = {}, {}
    for folder in PRODUCTION:
        for path in sorted((ROOT / folder).rglob("*.py")):
            name = path.relative_to(ROOT).as_posix()
            text = path.read_text()
            modules[name] = len(text.splitlines())
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.ClassDef) and node.end_lineno is not None:
                    classes[f"{name}:{node.name}"] = node.end_lineno - node.lineno + 1
    return modules, classes


def test_no_production_module_or_class_is_over_its_limit() -> None:
    modules, classes = _sizes()
    assert "sim/cli/up.py" in modules and "sim/cli/supervisor.py:Supervisor" in classes  # it reads the tree
    assert {m: n for m, n in modules.items() if n > MAX_MODULE_LINES} == {}
    assert {c: n for c, n in classes.items() if n > MAX_CLASS_LINES and c not in OVER_FOR_NOW} == {}


def test_the_launchers_modules_stay_well_inside_the_limits() -> None:
    modules, classes = _sizes()
    launcher = ("sim/cli/up.py", "sim/cli/plan.py", "sim/cli/supervisor.py", "sim/cli/process.py")
    assert all(modules[m] <= 450 for m in launcher), {m: modules[m] for m in launcher}
    assert all(n <= 250 for c, n in classes.items() if c.split(":")[0] in launcher)
