"""The generic top-level names (agents, bridge, sim) must resolve to this project from anywhere."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_packages_are_ours_from_a_neutral_directory(tmp_path: Path) -> None:
    code = (
        "import agents, bridge, sim, pathlib, sys;"
        "print('\\n'.join(str(pathlib.Path(m.__file__).resolve().parent.parent) for m in (agents, bridge, sim)))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    for line in out.stdout.split():
        assert Path(line) == ROOT, out.stdout


def test_importing_the_leader_does_not_import_casadi(tmp_path: Path) -> None:
    code = "import sys, agents.leader, agents.scenario; print('casadi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
