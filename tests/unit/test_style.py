"""The tree stays `ruff` clean (the project's standard; config in pyproject.toml) and within the size rule.

Size rule: no module of agents/, bridge/, sim/ or bench/ over 600 lines, no class over 400 (split by concern).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_ruff_is_clean() -> None:
    ruff = shutil.which("ruff") or str(Path(__import__("sys").executable).with_name("ruff"))
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (it is in the test extra)")
    out = subprocess.run([ruff, "check", "--output-format", "concise", "."], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 400
SIZED_PACKAGES = ("agents", "bridge", "sim", "bench")

# Known offenders being fixed, (file, class) -> why it is here. Each entry is temporary: the test fails once the
# class is back under the limit, so the entry is removed with the fix (see test_the_allowlist_names_only_offenders).
KNOWN_OVERSIZED_CLASSES: dict[tuple[str, str], str] = {}


def _sizes() -> tuple[dict[str, int], dict[tuple[str, str], int]]:
    """Lines of every module under SIZED_PACKAGES, and of every class in them (nested ones too)."""
    modules: dict[str, int] = {}
    classes: dict[tuple[str, str], int] = {}
    for package in SIZED_PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if ".venv" in path.parts:
                continue
            name = path.relative_to(ROOT).as_posix()
            text = path.read_text()
            modules[name] = len(text.splitlines())
            for node in ast.walk(ast.parse(text, filename=name)):
                if isinstance(node, ast.ClassDef):
                    assert node.end_lineno is not None
                    # From the first decorator: what a reader scrolls through is the class.
                    start = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                    classes[(name, node.name)] = node.end_lineno - start + 1
    return modules, classes


def test_no_module_over_600_lines_and_no_class_over_400() -> None:
    modules, classes = _sizes()
    assert len(modules) > 50, "the size rule found almost no modules: is ROOT wrong?"
    too_long = [f"{name}: {n} lines (max {MAX_MODULE_LINES})" for name, n in modules.items() if n > MAX_MODULE_LINES]
    too_long += [f"{name}: class {cls}: {n} lines (max {MAX_CLASS_LINES})" for (name, cls), n in classes.items()
                 if n > MAX_CLASS_LINES and (name, cls) not in KNOWN_OVERSIZED_CLASSES]
    assert not too_long, "split these by concern:\n" + "\n".join(too_long)


def test_the_allowlist_names_only_offenders() -> None:
    # An entry whose class is gone or back under the limit must leave the list, or it would hide a regrowth.
    _, classes = _sizes()
    stale = [f"{name}: class {cls}" for name, cls in KNOWN_OVERSIZED_CLASSES
             if classes.get((name, cls), 0) <= MAX_CLASS_LINES]
    assert not stale, "fixed: remove from KNOWN_OVERSIZED_CLASSES:\n" + "\n".join(stale)
