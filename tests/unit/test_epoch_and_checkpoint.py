"""The realtime start hand-off (the launcher fixes the epoch once every participant is ready), the plant
checkpoint's rate and what a restart resumes from, and the recorder's real-time counters."""

from __future__ import annotations

import argparse
import datetime
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents import wire
from agents.bus import KeySpace
from agents.errors import SwarmError
from agents.runtime import (
    EPOCH_FROM_LAUNCHER,
    RunSettings,
    StopFlag,
    await_epoch,
    epoch_argument,
    epoch_reply,
    initial_epoch,
    realtime_epoch,
)
from agents.scenario import Scenario
from sim.cli import up as launch
from sim.cli.plan import FAULT_STATE_FILE, RunConfig, plan_run
from sim.cli.process import with_epoch
from sim.results.recorder import Recorder, valid_status
from sim.world.plant_link import PlantLink

ROOT = Path(__file__).resolve().parents[2]
KEYS = KeySpace("t", "run1")


# --------------------------------------------------------------------------------------------- --epoch
def test_epoch_argument_absent_means_now_launcher_means_ask() -> None:
    assert epoch_argument("12.5") == 12.5 and epoch_argument(EPOCH_FROM_LAUNCHER) == EPOCH_FROM_LAUNCHER
    for bad in ("nan", "inf", "soon"):
        with pytest.raises(argparse.ArgumentTypeError):
            epoch_argument(bad)
    before = time.monotonic()
    assert before <= initial_epoch(None) <= time.monotonic()  # type: ignore[operator]  # field use: now
    assert initial_epoch(EPOCH_FROM_LAUNCHER) is None
    assert initial_epoch(3.0) == 3.0


class _LauncherBus:
    """A bus whose launcher answers `replies` in turn (None: not yet; "none": no launcher), maybe publishing."""

    def __init__(self, replies: list[float | str | None], publish_after: int | None = None,
                 published: float = 0.0) -> None:
        self.replies, self.queries, self.publish_after, self.published = replies, 0, publish_after, published
        self.subscriptions: list[tuple[str, Any]] = []

    def subscribe(self, key: str, callback: Any) -> None:
        self.subscriptions.append((key, callback))

    def query(self, key: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        assert key == KEYS.epoch
        self.queries += 1
        if self.publish_after is not None and self.queries == self.publish_after:
            for _, callback in self.subscriptions:
                callback(key, epoch_reply(self.published))
        reply = self.replies[min(self.queries - 1, len(self.replies) - 1)]
        if reply == "none":
            return []
        return [(key, epoch_reply(reply))]  # type: ignore[arg-type]


def test_a_wall_clock_epoch_is_the_same_instant_on_hosts_whose_monotonic_clocks_differ() -> None:
    # Two hosts with synchronised wall clocks (chrony) and monotonic clocks of different origins (boot times):
    # each converts the same ISO time to its own monotonic clock; the epochs are the same wall instant.
    wall = 1_765_646_400.0  # 2025-12-13T17:20:00Z
    start = "2025-12-13T17:30:00Z"  # 600 s later
    host_a = epoch_argument(start, wall_now=wall, monotonic_now=1_000.0)
    host_b = epoch_argument(start, wall_now=wall + 0.002, monotonic_now=98_765.0)  # read 2 ms later there
    assert host_a == pytest.approx(1_600.0, abs=1e-6) and host_b == pytest.approx(99_364.998, abs=1e-6)
    assert epoch_argument("2025-12-13T18:30:00+01:00", wall_now=wall, monotonic_now=1_000.0) == pytest.approx(1_600.0)
    now = epoch_argument(datetime.datetime.now(datetime.UTC).isoformat())  # type: ignore[arg-type]
    assert abs(now - time.monotonic()) < 0.5  # type: ignore[operator]  # the clock reads, even under a VM stall


def test_an_epoch_without_a_zone_or_of_no_known_form_is_refused_with_the_reason(capsys: Any) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--epoch", type=epoch_argument)
    with pytest.raises(SystemExit):
        parser.parse_args(["--epoch", "2025-12-13T17:30:00"])  # each host would read it in its own zone
    assert "no time zone" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["--epoch", "tomorrow"])
    assert "ISO 8601" in capsys.readouterr().err


def test_await_epoch_waits_while_the_launcher_says_not_yet() -> None:
    epoch = time.monotonic() + 0.3
    bus = _LauncherBus([None, None, epoch])
    assert await_epoch(bus, KEYS, threading.Event(), poll_s=0.01) == epoch  # type: ignore[arg-type]
    assert bus.queries == 3 and bus.subscriptions[0][0] == KEYS.epoch


def test_await_epoch_hears_the_published_epoch() -> None:
    epoch = time.monotonic() + 0.3
    bus = _LauncherBus([None], publish_after=2, published=epoch)
    assert await_epoch(bus, KEYS, threading.Event(), poll_s=0.01) == epoch  # type: ignore[arg-type]


def test_an_epoch_no_launcher_would_send_is_ignored() -> None:
    # A forged epoch 1e6 s ahead kept every process of a run waiting ("the run did not finish in time").
    now = time.monotonic()
    genuine = now + 0.3
    bus = _LauncherBus([now + 1e6, now - 1e4, genuine])
    assert await_epoch(bus, KEYS, threading.Event(), poll_s=0.01) == genuine  # type: ignore[arg-type]
    assert bus.queries == 3


def test_await_epoch_without_a_launcher_fails_clearly() -> None:
    bus = _LauncherBus(["none"])
    started = time.monotonic()
    with pytest.raises(SwarmError, match=r"no launcher answered.*--epoch"):
        await_epoch(bus, KEYS, threading.Event(), silence_s=0.1, poll_s=0.01)  # type: ignore[arg-type]
    assert time.monotonic() - started < 2.0


def test_await_epoch_gives_up_when_stopped_and_ignores_garbage() -> None:
    stop = threading.Event()
    bus = _LauncherBus([None])
    bus.query = lambda key, timeout_s=1.0: (stop.set(), [(key, b"{not json"), (key, b'{"epoch": true}')])[1]  # type: ignore[method-assign]
    assert await_epoch(bus, KEYS, stop, poll_s=0.01) is None  # type: ignore[arg-type]


def test_a_given_epoch_is_used_without_asking() -> None:
    settings = RunSettings(KEYS, "realtime", 1.0, 42.0)
    assert realtime_epoch(settings, None, StopFlag()) == 42.0  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------- launcher
def _launcher(mode: str, tmp_path: Path) -> launch.Launch:
    """`swarm up ex1`'s run, planned and ready to supervise, with nothing started."""
    args = launch.build_parser().parse_args(["ex1", "--mode", mode, "--out", str(tmp_path), "--run", "r1", "--quiet"])
    config = RunConfig.from_args(args)
    return launch.Launch(plan_run(config, launch.write_secrets(config), now=time.monotonic()), launch.StopSignal())


def _epoch_args(launcher: launch.Launch) -> dict[str, str]:
    return {name: child.argv[child.argv.index("--epoch") + 1] for name, child in launcher.children.items()
            if "--epoch" in child.argv}


class _PutBus:
    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, payload))


def test_realtime_processes_wait_for_the_epoch_until_everyone_is_ready(tmp_path: Path) -> None:
    launcher = _launcher("realtime", tmp_path)
    assert set(_epoch_args(launcher)) == {"proxy", "leader", "follower1", "follower2", "follower3"}
    assert set(_epoch_args(launcher).values()) == {EPOCH_FROM_LAUNCHER}
    assert launcher.epoch is None and launcher.status_json()["epoch"] is None
    bus = _PutBus()
    gate = launcher.gate
    gate.ready_by = time.monotonic() + 60.0
    for token in ("0", "1", "2", "recorder"):
        launcher.board.on_alive(KEYS.alive(token), True)
    assert gate.step(bus, time.monotonic()) is None  # type: ignore[arg-type]
    assert launcher.epoch is None and not bus.puts and gate.open  # follower 3 is not ready
    launcher.board.on_alive(KEYS.alive("3"), True)
    before = time.monotonic()
    assert gate.step(bus, time.monotonic()) is None  # type: ignore[arg-type]
    epoch = launcher.epoch
    assert epoch is not None and before + launch.EPOCH_MARGIN_S <= epoch <= time.monotonic() + launch.EPOCH_MARGIN_S
    assert bus.puts == [(launcher.config.keys.epoch, epoch_reply(epoch))] and not gate.open
    # A process restarted from now on is told the epoch on its command line.
    assert set(_epoch_args(launcher).values()) == {repr(epoch)}
    assert json.loads(epoch_reply(epoch))["epoch"] == epoch


def test_a_swarm_that_never_gets_ready_stops_saying_who(tmp_path: Path) -> None:
    launcher = _launcher("realtime", tmp_path)
    launcher.gate.ready_by = time.monotonic() - 1.0
    launcher.board.on_alive(KEYS.alive("1"), True)
    failure = launcher.gate.step(_PutBus(), time.monotonic())  # type: ignore[arg-type]
    assert failure is not None and "leader" in failure and "follower2" in failure and "follower1" not in failure
    launcher.board.on_alive(KEYS.alive("1"), False)  # a token that goes is not ready any more
    assert "follower1" in launcher.gate.not_ready()


def test_a_follower_given_up_on_before_t0_is_not_waited_for(tmp_path: Path) -> None:
    launcher = _launcher("realtime", tmp_path)
    for token in ("0", "1", "3", "recorder"):
        launcher.board.on_alive(KEYS.alive(token), True)
    assert launcher.gate.not_ready() == ["follower2"]
    launcher.children["follower2"].gave_up = "its vehicle refused it (exit code 3): not restarted"
    bus = _PutBus()
    assert launcher.gate.step(bus, time.monotonic()) is None and launcher.epoch is not None  # type: ignore[arg-type]
    assert bus.puts == [(launcher.config.keys.epoch, epoch_reply(launcher.epoch))]


def test_while_it_waits_the_launcher_says_whom_it_waits_for(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    launcher = _launcher("realtime", tmp_path)
    for token in ("0", "1", "3", "recorder"):
        launcher.board.on_alive(KEYS.alive(token), True)
    started = launcher.gate.started
    assert launcher.gate.step(_PutBus(), started + 1.0) is None  # type: ignore[arg-type]
    assert "waiting" not in capsys.readouterr().out  # not at once: most starts take a few seconds
    assert launcher.gate.step(_PutBus(), started + launch.WAITING_REPORT_S + 0.1) is None  # type: ignore[arg-type]
    said = capsys.readouterr().out
    assert "waiting for follower2 (" in said and "follower1" not in said
    assert launcher.gate.step(_PutBus(), started + launch.WAITING_REPORT_S + 0.2) is None  # type: ignore[arg-type]
    assert capsys.readouterr().out == ""  # once per WAITING_REPORT_S, not every pass


def test_lockstep_keeps_a_fixed_epoch_on_the_command_line(tmp_path: Path) -> None:
    launcher = _launcher("lockstep", tmp_path)
    values = set(_epoch_args(launcher).values())
    assert len(values) == 1 and float(values.pop()) == launcher.epoch


def test_with_epoch_replaces_only_the_launcher_placeholder() -> None:
    argv = ["x", "--epoch", EPOCH_FROM_LAUNCHER, "--id", "launcher"]
    assert with_epoch(argv, 5.5) == ["x", "--epoch", "5.5", "--id", "launcher"]
    assert with_epoch(["--epoch", "1.0"], 5.5) == ["--epoch", "1.0"]


def test_the_launcher_removes_a_previous_runs_results_plant_checkpoints_and_faults(tmp_path: Path) -> None:
    for name in ("plant1.json", "summary.json", "log.csv", FAULT_STATE_FILE, "keep.txt"):
        (tmp_path / name).write_text("{}")
    launch.prepare_output(_launcher("lockstep", tmp_path).config)
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["keep.txt"]


# ------------------------------------------------------------------------------------------ checkpoint
class _Clock:
    def __init__(self) -> None:
        self.now = 500.0

    def monotonic(self) -> float:
        return self.now


def _written(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def test_realtime_checkpoints_at_most_once_a_second_and_at_close(ex1: Scenario, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(time, "monotonic", clock.monotonic)
    path = tmp_path / "plant1.json"
    link = PlantLink(ex1.agent(1), path, min_interval_s=1.0)
    link.start(1.0)
    link.tick(0.0)
    link.command(np.array([0.5]))
    assert _written(path)["t"] == 0.0  # the first command writes
    for k in range(1, 4):  # commands 0.25 s of wall time apart (binary-exact): no write inside the second
        clock.now += 0.25
        link.tick(0.25 * k)
        link.command(np.array([0.1 * k]))
    assert _written(path)["t"] == 0.0
    clock.now += 0.25  # one second after the first write
    link.tick(1.0)
    link.command(np.array([-0.5]))
    first = _written(path)
    assert first["t"] == 1.0 and first["u"] == [-0.5] and first["state"] == link.plant.state.tolist()
    clock.now += 0.25
    link.tick(1.25)
    link.command(np.array([0.25]))
    assert _written(path)["t"] == 1.0
    link.close()
    assert _written(path) == {"t": 1.25, "state": link.plant.state.tolist(), "u": [0.25]}  # the newest at close


def test_lockstep_still_checkpoints_at_every_command(ex1: Scenario, tmp_path: Path) -> None:
    path = tmp_path / "plant1.json"
    link = PlantLink(ex1.agent(1), path)
    link.start(1.0)
    for k in range(3):
        link.tick(0.2 * k)
        link.command(np.array([0.1 * k]))
        assert _written(path)["t"] == pytest.approx(0.2 * k) and _written(path)["u"] == [pytest.approx(0.1 * k)]


def test_a_checkpoint_rewritten_in_place_leaves_no_tail_of_a_longer_older_one(ex1: Scenario, tmp_path: Path) -> None:
    # The record is rewritten in place (one pwrite): a previous incarnation's longer file must not leave bytes
    # behind that break the JSON or survive into the new record.
    path = tmp_path / "plant1.json"
    path.write_text(json.dumps({"t": 0.0, "state": [0.0, 0.0, 0.0], "u": [0.0], "note": "x" * 5000}))
    link = PlantLink(ex1.agent(1), path)
    link.start(1.0)
    link.tick(0.2)
    link.command(np.array([0.5]))
    assert _written(path) == {"t": 0.2, "state": link.plant.state.tolist(), "u": [0.5]}
    link.close()
    assert _written(path)["u"] == [0.5]


def test_a_restart_resumes_the_plant_from_the_checkpoint_and_integrates_to_now(ex1: Scenario, tmp_path: Path) -> None:
    # The checkpoint is up to ~1 s old: the restarted plant continues the same system from its stamp under its
    # held input, to the restarted follower's first tick. Compared with a plant that ran through uninterrupted
    # under the same held input: equal to rounding (1e-12; the same RK4 over the same interval, split once).
    path = tmp_path / "plant1.json"
    link = PlantLink(ex1.agent(1), path, min_interval_s=1.0)
    link.start(1.0)
    link.tick(0.4)
    link.command(np.array([1.0]))  # written: t = 0.4
    through = PlantLink(ex1.agent(1))
    through.start(1.0)
    through.tick(0.4)
    through.command(np.array([1.0]))
    through.tick(1.7)
    restarted = PlantLink(ex1.agent(1), path, min_interval_s=1.0)
    restarted.start(1.0)
    assert restarted.resumed and restarted.time_s == 0.4 and restarted.held.tolist() == [1.0]
    restarted.tick(1.7)
    np.testing.assert_allclose(restarted.plant.state, through.plant.state, rtol=0, atol=1e-12)


def test_a_plant_that_never_started_does_not_overwrite_the_checkpoint_at_close(ex1: Scenario, tmp_path: Path) -> None:
    path = tmp_path / "plant1.json"
    path.write_text(json.dumps({"t": 3.0, "state": [1.0, 2.0, 3.0], "u": [0.0]}))
    PlantLink(ex1.agent(1), path, min_interval_s=1.0).close()  # e.g. the vehicle link never came up
    assert _written(path)["t"] == 3.0


# -------------------------------------------------------------------------------------------- recorder
def _status(agent: int, t: float, missed: int, late: int, pid: int = 100) -> bytes:
    body = {"agent": agent, "t": t, "pid": pid, "x": [0.0] * 3, "xi": [0.0] * 3, "S": [0.0] * 9, "D": [0.0] * 3,
            "u": [0.0], "source": "mpc", "solve_ms": 1.0, "sliding": 0.0, "feasible": True, "cS": 1.0, "cD": 1.0,
            "missed_deadlines": missed, "late_ticks": late, "superseded": 0, "received": 0, "rejected": {},
            "tick": round(t / 0.01), "instant": t, "solve_cpu_ms": 1.0, "weights": {}, "fallbacks": 0, "silent_s": 0.0,
            "lift_off": False,
            "vehicle": {}}
    return wire.encode_map("status", body)


def _counters(agent: int, pid: int = 100, **counts: int) -> bytes:
    if agent == 0:
        body = {"agent": 0, "t": 0.4, "pid": pid, "final": True, "published": 10, "late_ticks": 0}
    else:
        body = {"agent": agent, "t": 0.4, "pid": pid, "final": True, "received": 0, "rejected": {}, "fallbacks": 0,
                "missed_deadlines": 0, "late_ticks": 0, "superseded": 0}
    return wire.encode_map("counters", {**body, **counts})


@pytest.mark.parametrize("change", [
    {"solve_ms": "fast"}, {"t": float("nan")}, {"agent": True}, {"agent": 2}, {"cS": None}, {"feasible": 1},
    {"source": 3}, {"weights": {"0-1": "heavy"}}, {"weights": [1.0]}, {"rejected": {"shape": -1}},
    {"received": 1.5}, {"solve_cpu_ms": float("inf")}, {"S": [0.0] * 8}, {"x": [0.0, 0.0, float("nan")]},
])
def test_a_status_the_log_or_the_table_could_not_use_is_refused(ex1: Scenario, change: dict[str, Any]) -> None:
    # Each of these passed the recorder's old shape check and then failed its results at the end of the run
    # (float("fast")), or the launcher's table while it ran. The agent must also be the key's (2 on status/1).
    good = wire.decode_map(_status(1, 0.2, 0, 0), "status")
    assert valid_status(ex1, KEYS.status(1), good)
    assert not valid_status(ex1, KEYS.status(1), {**good, **change})


def test_the_recorder_reports_the_final_counters(ex1: Scenario) -> None:
    recorder = Recorder(ex1, 1, "realtime")
    for agent in (1, 2, 3):
        recorder.take(KEYS.status(agent), _status(agent, 0.2, 1, 2))
    recorder.take(KEYS.status(1), _counters(1, missed_deadlines=3, late_ticks=7, superseded=1))
    recorder.take(KEYS.status(1), _status(1, 0.4, 1, 2))  # a late-arriving status does not undo the final report
    recorder.take(KEYS.status(0), _counters(0, late_ticks=5))
    recorder.take(KEYS.status(2), _counters(3, late_ticks=1))  # on another node's key
    recorder.take(KEYS.status(2), _counters(2, late_ticks=-1))  # not a count
    counters = recorder.realtime_counters()
    assert counters["followers"]["1"] == {"missed_deadlines": 3, "late_ticks": 7, "superseded": 1, "final": True,
                                          "incarnations": 1}
    assert counters["followers"]["2"] == {"missed_deadlines": 1, "late_ticks": 2, "superseded": 0, "final": False,
                                          "incarnations": 1}
    assert counters["leader"] == {"late_ticks": 5, "final": True, "incarnations": 1}
    assert counters["missed_deadlines"] == 5 and counters["late_ticks"] == 11
    assert recorder.rejected == {"shape": 2}
    assert recorder.status_rows == 4  # counters are not log rows


def test_an_invalid_status_is_counted_once_under_its_reason(ex1: Scenario) -> None:
    recorder = Recorder(ex1, 1, "realtime")
    bad = wire.decode_map(_status(1, 0.2, 0, 0), "status")
    bad["xi"] = [0.0, float("nan"), 0.0]
    recorder.take(KEYS.status(1), wire.encode_map("status", {k: v for k, v in bad.items() if k not in ("v", "k")}))
    recorder.take(KEYS.status(1), wire.encode_map("bogus", {"agent": 1}))
    assert recorder.rejected == {"shape": 1, "kind": 1}
    assert recorder.status_rows == 0


def test_a_restarted_followers_incarnations_are_summed(ex1: Scenario) -> None:
    recorder = Recorder(ex1, 1, "realtime")
    recorder.take(KEYS.status(2), _status(2, 3.0, 2, 4, pid=100))  # killed (-9) after this: no final report
    recorder.take(KEYS.status(2), _status(2, 5.0, 0, 1, pid=200))
    recorder.take(KEYS.status(2), _counters(2, pid=200, missed_deadlines=1, late_ticks=3, superseded=0))
    two = recorder.realtime_counters()["followers"]["2"]
    assert two == {"missed_deadlines": 3, "late_ticks": 7, "superseded": 0, "final": False, "incarnations": 2}


def test_the_summary_has_the_counters_in_realtime_only(ex1: Scenario) -> None:
    for mode, expected in (("realtime", True), ("lockstep", False)):
        recorder = Recorder(ex1, 1, mode)
        for agent in (1, 2, 3):
            recorder.take(KEYS.status(agent), _status(agent, 0.0, 0, 0))
        assert ("realtime" in recorder.summary_extra()) is expected


# ------------------------------------------------------------------------------------- the run's verdict
def _summary_with(tmp_path: Path, completeness: dict[str, Any]) -> None:
    (tmp_path / "summary.json").write_text(json.dumps({
        "scenario": "ex1", "seed": 1, "duration_s": 30.0, "mode": "lockstep", "completeness": completeness,
        "agents": [{"id": a} for a in (1, 2, 3)]}))


def test_incomplete_results_at_the_end_of_a_run_are_an_error_with_the_reason(tmp_path: Path) -> None:
    launcher = _launcher("lockstep", tmp_path)
    launcher.stop_reason = "end of run"
    with pytest.raises(SwarmError, match=r"no summary\.json"):
        launcher.finish()
    _summary_with(tmp_path, {"rows_complete": False, "problems": ["follower 2: 4 of 151 rows missing"],
                             "followers": {}})
    with pytest.raises(SwarmError, match="follower 2: 4 of 151"):
        launcher.finish()
    written = json.loads((tmp_path / "summary.json").read_text())["completeness"]
    assert not written["complete"] and written["stop_reason"] == "end of run"
    assert written["processes"]["recorder"] == {"restarts": 0, "exit_codes": [], "gave_up": False}
    _summary_with(tmp_path, {"rows_complete": True, "problems": [], "followers": {}})
    launcher.finish()  # complete: no error
    assert json.loads((tmp_path / "summary.json").read_text())["completeness"]["complete"]


def test_a_process_given_up_on_or_an_unhealthy_end_is_recorded_and_left_to_the_exit_code(tmp_path: Path) -> None:
    launcher = _launcher("lockstep", tmp_path)
    launcher.children["follower2"].gave_up = "died 9 times"
    launcher.stop_reason = "follower2 died 9 times (see x)"
    _summary_with(tmp_path, {"rows_complete": True, "problems": [], "followers": {}})
    launcher.finish()  # not the end of the run: supervise's code (1) already says it failed
    written = json.loads((tmp_path / "summary.json").read_text())["completeness"]
    assert not written["complete"] and written["processes"]["follower2"]["gave_up"]
    assert written["processes"]["follower2"]["gave_up_reason"] == "died 9 times"
    assert "follower2 was given up on after 0 restarts (died 9 times)" in written["problems"]
    assert any("did not end" in p for p in written["problems"])


def test_a_router_outage_explains_the_rows_lost_meanwhile(tmp_path: Path) -> None:
    launcher = _launcher("realtime", tmp_path)
    launcher.stop_reason = "end of run"
    launcher.supervisor.outages.spans = [[4.0, 6.0]]
    gap = {"from_s": 4.6, "to_s": 5.4, "rows": 5, "cause": "lost"}
    follower = {"expected": 100, "gaps": [gap], "unaccounted": 5, "tolerance": 1, "missing_by_cause": {"lost": 5}}
    _summary_with(tmp_path, {"rows_complete": False, "problems": ["follower 1: 5 of 100"],
                             "followers": {"1": follower}})
    launcher.finish()
    written = json.loads((tmp_path / "summary.json").read_text())["completeness"]
    assert written["complete"] and written["followers"]["1"]["missing_by_cause"] == {"router": 5}
    assert written["router_outages_s"] == [[4.0, 6.0]]
