"""`swarm sitl`'s fleet with stand-in autopilot executables (real processes, no autopilot needed): start, ready,
stop, no orphans, clear errors. Real PX4 SIH / ArduCopter flights are tests/integration/test_sitl.py (marked sitl)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from sim.sitl.fleet import ARDUPILOT, PX4, SitlError, SitlFleet, parse_params, resolve_build

FAKE_PX4 = textwrap.dedent("""\
    #!{python}
    import signal, sys, time
    # Like PX4 SITL: prints its instance, then "Ready for takeoff!", runs until SIGTERM.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print("INFO  [px4] instance", sys.argv[sys.argv.index("-i") + 1], flush=True)
    time.sleep(0.3)
    print("INFO  [commander] Ready for takeoff!", flush=True)
    while True:
        time.sleep(0.1)
    """)


def _build(tmp_path: Path, body: str) -> Path:
    build = tmp_path / "px4_sitl_default"
    (build / "bin").mkdir(parents=True)
    (build / "etc").mkdir()
    exe = build / "bin" / "px4"
    exe.write_text(body.format(python=sys.executable))
    exe.chmod(0o755)
    return build


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"  # a zombie is gone


def test_a_fleet_starts_waits_for_ready_and_stops_every_instance(tmp_path: Path) -> None:
    fleet = SitlFleet(PX4, _build(tmp_path, FAKE_PX4), 3, first=101, workroot=tmp_path / "work")
    fleet.start(ready_timeout_s=20.0)
    pids = [i.process.pid for i in fleet.instances]
    assert [i.number for i in fleet.instances] == [101, 102, 103]
    assert [i.api_port for i in fleet.instances] == [14641, 14642, 14643]
    assert all(i.ready_s is not None and i.ready_s >= 0.3 for i in fleet.instances)
    assert "instance 102" in (tmp_path / "work" / "instance-102" / "console.log").read_text()
    assert (tmp_path / "work").stat().st_mode & 0o077 == 0  # private to its user
    fleet.stop()
    assert not any(_alive(pid) for pid in pids)
    assert not list((tmp_path / "work").glob("instance-*"))  # removed (not kept)


def test_an_instance_that_dies_while_starting_is_a_clear_error_and_the_others_are_stopped(tmp_path: Path) -> None:
    dying = "#!{python}\nimport sys\nprint('ERROR [px4] PX4 server already running for instance 1')\nsys.exit(1)\n"
    fleet = SitlFleet(PX4, _build(tmp_path, dying), 2, first=111, workroot=tmp_path / "work")
    with pytest.raises(SitlError, match=r"(?s)exited with 1 while starting.*already running"):
        fleet.start(ready_timeout_s=10.0)
    assert fleet.instances == []


def test_missing_builds_and_bad_parameters_are_refused_with_what_was_looked_for(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PX4_SITL_BUILD", raising=False)
    with pytest.raises(SitlError, match="give --build PATH or set PX4_SITL_BUILD"):
        resolve_build(PX4, None)
    with pytest.raises(SitlError, match=r"no ArduCopter SITL binary.*build/sitl/bin/arducopter"):
        resolve_build(ARDUPILOT, tmp_path)
    for bad, rule in (("SIH_KDV", "NAME=VALUE"), ("=1", "NAME=VALUE"), ("A=x", "number"), ("A=nan", "finite")):
        with pytest.raises(ValueError, match=rule):
            parse_params([bad])
    assert parse_params(["sih_kdv=0"]) == [("SIH_KDV", 0.0)]


def test_swarm_sitl_stops_its_instances_on_sigterm_and_says_why(tmp_path: Path) -> None:
    build = _build(tmp_path, FAKE_PX4)
    process = subprocess.Popen([sys.executable, "-m", "sim.cli", "sitl", "px4", "--count", "2", "--first", "121",
                                "--build", str(build), "--workdir", str(tmp_path / "w")],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert process.stdout is not None
    line = process.stdout.readline()
    deadline = time.monotonic() + 30.0
    while "instance(s) up" not in line and time.monotonic() < deadline:
        line = process.stdout.readline()
    assert "udpin:0.0.0.0:14661" in line and "udpin:0.0.0.0:14662" in line
    children = subprocess.run(["pgrep", "-P", str(process.pid)], capture_output=True, text=True).stdout.split()
    assert len(children) == 2
    process.send_signal(signal.SIGTERM)
    rest = process.communicate(timeout=20.0)[0]
    assert process.returncode == 0
    assert "sitl stopping: signal SIGTERM" in rest
    assert not any(_alive(int(pid)) for pid in children)
