"""`swarm up`'s supervisor: the restart policy by role (pure), and the supervisor applying it to real (tiny)
processes: a follower whose vehicle refused it is given up on at once while the run goes on, a crash is
restarted after its backoff, a child that keeps dying ends the run, and every child is stopped."""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
from pathlib import Path

import pytest

from sim.cli import up
from sim.cli.common import VEHICLE_REFUSED_EXIT_CODE
from sim.cli.plan import ChildSpec, Plan, Role, RunConfig, plan_run
from sim.cli.supervisor import Action, ExitContext, RestartPolicy, Supervisor

POLICY = RestartPolicy()
LOCKSTEP = ExitContext("lockstep", external_router=False, epoch_fixed=True, run_over=False)
REALTIME_STARTING = ExitContext("realtime", external_router=False, epoch_fixed=False, run_over=False)
REALTIME_RUNNING = ExitContext("realtime", external_router=False, epoch_fixed=True, run_over=False)


def test_a_finished_participant_is_done_and_a_refused_follower_is_given_up_on_at_once() -> None:
    for role in (Role.FOLLOWER, Role.LEADER):
        assert POLICY.on_exit(role, 0, 0, LOCKSTEP).action is Action.FINISHED
    refused = POLICY.on_exit(Role.FOLLOWER, VEHICLE_REFUSED_EXIT_CODE, 0, REALTIME_RUNNING)
    assert refused.action is Action.GIVE_UP and "refused" in refused.reason
    # Only a follower has a vehicle: another child's exit 3 is a crash like any other.
    assert POLICY.on_exit(Role.LEADER, VEHICLE_REFUSED_EXIT_CODE, 0, LOCKSTEP).action is Action.RESTART


def test_a_crash_is_restarted_with_exponential_backoff_and_the_ninth_death_ends_the_run() -> None:
    delays = [POLICY.on_exit(Role.FOLLOWER, -9, restarts, LOCKSTEP).delay_s for restarts in range(8)]
    assert delays == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0, 8.0]
    last = POLICY.on_exit(Role.RECORDER, 1, 8, LOCKSTEP)
    assert last.action is Action.END_RUN and last.gave_up and last.reason == "died 9 times"


def test_the_proxy_is_restarted_only_as_a_realtime_embedded_router_once_the_run_has_begun() -> None:
    assert POLICY.on_exit(Role.PROXY, -9, 0, REALTIME_RUNNING).action is Action.RESTART
    assert POLICY.on_exit(Role.PROXY, -9, 0, LOCKSTEP).action is Action.END_RUN  # it is the clock
    assert POLICY.on_exit(Role.PROXY, -9, 0, REALTIME_STARTING).action is Action.END_RUN
    external = dataclasses.replace(REALTIME_RUNNING, external_router=True)
    assert POLICY.on_exit(Role.PROXY, -9, 0, external).action is Action.END_RUN
    over = dataclasses.replace(REALTIME_RUNNING, run_over=True)
    assert POLICY.on_exit(Role.PROXY, 0, 0, over).action is Action.FINISHED  # it ends by itself after the run
    assert POLICY.on_exit(Role.PROXY, 0, 0, REALTIME_RUNNING).action is Action.RESTART


# ------------------------------------------------------------------------------------ real processes
def _python(code: str) -> tuple[str, ...]:
    return (sys.executable, "-c", code)


def _plan(tmp_path: Path, **programs: tuple[Role, str]) -> Plan:
    """ex1's lockstep plan with its children replaced by ``programs`` (name: role, Python code)."""
    config = RunConfig.from_args(up.build_parser().parse_args(["ex1", "--out", str(tmp_path), "--insecure"]))
    children = tuple(ChildSpec(name, role, _python(code), tmp_path / f"{name}.log")
                     for name, (role, code) in programs.items())
    return dataclasses.replace(plan_run(config, {}, now=time.monotonic()), children=children)


def _exited(supervisor: Supervisor, *names: str) -> None:
    for name in names:
        process = supervisor.children[name].process
        assert process is not None
        process.wait(timeout=20)


def test_a_follower_refused_by_its_vehicle_is_never_restarted_and_the_run_goes_on(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sleeper = "import time; time.sleep(0.5)"
    refused = f"raise SystemExit({VEHICLE_REFUSED_EXIT_CODE})"
    plan = _plan(tmp_path, leader=(Role.LEADER, sleeper), follower1=(Role.FOLLOWER, refused),
                 follower2=(Role.FOLLOWER, sleeper))
    supervisor = Supervisor(plan)
    supervisor.start("leader", "follower1", "follower2")
    _exited(supervisor, "follower1")
    now = time.monotonic()
    assert supervisor.poll(now) is None  # the others go on
    given_up = supervisor.children["follower1"]
    assert given_up.gave_up is not None and given_up.restarts == 0
    assert given_up.exit_codes == [VEHICLE_REFUSED_EXIT_CODE]
    assert "follower1: its vehicle refused it" in capsys.readouterr().out
    assert supervisor.poll(now + 60.0) is None and given_up.process is None  # never started again
    _exited(supervisor, "leader", "follower2")
    assert supervisor.poll(time.monotonic()) == (0, "end of run")
    processes = supervisor.processes()
    assert processes["follower1"]["gave_up"] and "refused" in str(processes["follower1"]["gave_up_reason"])
    assert processes["follower2"] == {"restarts": 0, "exit_codes": [0], "gave_up": False}
    assert supervisor.gave_up == ["follower1"]


def test_a_crashed_follower_is_restarted_after_its_backoff(tmp_path: Path) -> None:
    plan = _plan(tmp_path, leader=(Role.LEADER, "import time; time.sleep(30)"),
                 follower1=(Role.FOLLOWER, "raise SystemExit(1)"))
    starts: list[str] = []
    supervisor = Supervisor(plan, on_start=lambda child: starts.append(child.name))
    supervisor.start("leader", "follower1")
    try:
        _exited(supervisor, "follower1")
        now = time.monotonic()
        assert supervisor.poll(now) is None
        crashed = supervisor.children["follower1"]
        assert crashed.restarts == 1 and crashed.process is None and crashed.next_start == pytest.approx(now + 0.5)
        assert supervisor.poll(now + 0.4) is None and crashed.process is None and not starts  # not yet
        assert supervisor.poll(now + 0.6) is None and crashed.process is not None and starts == ["follower1"]
        for k in range(2, 9):  # every later death waits longer, until the ninth ends the run
            _exited(supervisor, "follower1")
            now = time.monotonic()
            assert supervisor.poll(now) is None and crashed.restarts == k
            supervisor.poll(crashed.next_start)
        _exited(supervisor, "follower1")
        code, reason = supervisor.poll(time.monotonic())  # type: ignore[misc]
        assert code == 1 and reason.startswith("follower1 died 9 times") and crashed.gave_up == "died 9 times"
    finally:
        supervisor.stop_all(False, lambda: None)


def test_every_child_is_stopped_a_deaf_one_by_sigkill(tmp_path: Path) -> None:
    deaf = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    plan = _plan(tmp_path, proxy=(Role.PROXY, "import time; time.sleep(60)"),
                 recorder=(Role.RECORDER, "import time; time.sleep(60)"), leader=(Role.LEADER, deaf),
                 follower1=(Role.FOLLOWER, "import time; time.sleep(60)"))
    supervisor = Supervisor(plan)
    supervisor.start("proxy", "recorder", "leader", "follower1")
    deadline = time.monotonic() + 20
    while "up" not in (tmp_path / "leader.log").read_text() and time.monotonic() < deadline:
        time.sleep(0.05)  # the deaf one ignores SIGTERM from here on
    began = time.monotonic()
    supervisor.stop_all(False, lambda: None)
    assert time.monotonic() - began < 5.0  # interrupted: everything down within 5 s
    codes = {name: child.process.returncode for name, child in supervisor.children.items()}  # type: ignore[union-attr]
    assert codes == {"proxy": -signal.SIGTERM, "recorder": -signal.SIGTERM, "leader": -signal.SIGKILL,
                     "follower1": -signal.SIGTERM}
