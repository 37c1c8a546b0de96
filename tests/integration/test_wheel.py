"""A wheel, not the source tree: `pip install .` must give a `swarm` that knows its built-in scenarios.

The wheel is built from this checkout and installed, without its dependencies, into a fresh virtual
environment; the dependencies come from the test environment's site-packages through a path entry (a plain
path in a .pth file, so the test environment's editable-install hook, which would map ``agents`` back to this
source tree, is not run). The command runs from another directory, so nothing is found through the working tree.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _run(argv: list[str], cwd: Path, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout_s, env=env)


def test_an_installed_wheel_reproduces_a_built_in_scenario_from_another_directory(tmp_path: Path) -> None:
    # From a copy of the sources: a build/ left in the checkout by an earlier build would ship stale modules.
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "runs", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache"))
    dist = tmp_path / "dist"
    built = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(source)], tmp_path)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = dist.glob("ado_swarm-*.whl")
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    installed = _run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], tmp_path)
    assert installed.returncode == 0, installed.stderr[-2000:]
    target = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                       tmp_path).stdout.strip())
    (target / "zz_test_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = _run([str(python), "-c", "import agents, sim; print(agents.__file__); print(sim.__file__)"], elsewhere)
    assert where.returncode == 0, where.stderr
    for line in where.stdout.split():
        assert Path(line).is_relative_to(target), where.stdout  # the wheel's copy, not this checkout

    out = elsewhere / "result"
    done = _run([str(env_dir / "bin" / "swarm"), "reproduce", "ex2", "--duration", "2", "--no-figures",
                 "--out", str(out)], elsewhere)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "ex2" and summary["duration_s"] == 2.0
    assert len(summary["agents"]) == 5
