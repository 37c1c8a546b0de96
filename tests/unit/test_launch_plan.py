"""`swarm up`'s plan, built without starting or writing anything: what runs, with which arguments, environment and
role, for the runs the integration tests start for real (``sim.cli.plan``)."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import pytest

from agents.runtime import EPOCH_FROM_LAUNCHER
from sim.cli import up
from sim.cli.plan import (
    EXTERNAL_START_TIMEOUT_S,
    FAULT_STATE_FILE,
    LOCKSTEP_STARTUP_S,
    START_SLACK_S,
    Plan,
    Role,
    RunConfig,
    plan_run,
)
from sim.cli.process import mpc_phase, ready_timeout_s
from sim.cli.rundir import local_router_endpoint
from sim.network.proxy import FAULT_STATE_ENV

NOW = 1000.0
SECRETS = {name: Path(f"/secrets/{name}") for name in
           ("router", "proxy", "recorder", "launcher", "admin", *(f"node{i}" for i in range(6)),
            *(f"vehicle{i}" for i in range(1, 6)))}


def _plan(tmp_path: Path, *flags: str, secrets: dict[str, Path] | None = None) -> Plan:
    """The plan of `swarm up FLAGS`, its ports counted from 20000 (deterministic, nothing bound)."""
    args = up.build_parser().parse_args([*flags, "--out", str(tmp_path / "run"), "--run", "r1"])
    ports = itertools.count(20000)
    config = RunConfig.from_args(args)
    return plan_run(config, SECRETS if secrets is None and config.secure else (secrets or {}), now=NOW,
                    port=lambda _kind: next(ports))


def _flag(argv: tuple[str, ...], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def test_ex2_by_default_is_a_secure_lockstep_run_of_five_followers_on_simulated_vehicles(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    assert [c.name for c in plan.children] == ["proxy", "recorder", *(f"vehicle{i}" for i in range(1, 6)), "leader",
                                               *(f"follower{i}" for i in range(1, 6))]  # the start order
    assert {c.name: c.role for c in plan.children}["vehicle3"] is Role.VEHICLE
    assert all(c.argv[:2] == (sys.executable, "-m") for c in plan.children)
    assert plan.child("proxy").argv[2] == "sim.cli.proxy" and plan.child("vehicle1").argv[2] == "sim.vehicle"
    # Lockstep: one fixed epoch on every command line that takes one, and no readiness to wait for.
    assert plan.epoch == NOW + LOCKSTEP_STARTUP_S["sim"]
    assert {_flag(c.argv, "--epoch") for c in plan.children if "--epoch" in c.argv} == {repr(plan.epoch)}
    assert plan.ready_tokens == {}
    for i in range(1, 6):
        follower, vehicle = plan.child(f"follower{i}").argv, plan.child(f"vehicle{i}").argv
        # Each follower listens where its own vehicle sends, and both hold the same signing key.
        assert _flag(follower, "--vehicle") == f"udpin:127.0.0.1:{_flag(vehicle, '--api-remote-port')}"
        assert _flag(follower, "--signing-key") == _flag(vehicle, "--signing-key") == f"/secrets/vehicle{i}"
        assert "--auto-reengage" in follower and "--lockstep" in vehicle and "--mpc-phase" not in follower
        assert plan.child(f"follower{i}").zenoh_config == Path(f"/secrets/node{i}")
        assert plan.child(f"follower{i}").zenoh_roles == (f"node{i}", "agent")
    ports = [int(_flag(plan.child(f"vehicle{i}").argv, flag)) for i in range(1, 6)  # type: ignore[arg-type]
             for flag in ("--api-remote-port", "--api-local-port", "--gcs-local-port")]
    assert len(set(ports)) == 15
    assert plan.child("leader").zenoh_config == Path("/secrets/node0")
    assert plan.child("vehicle1").zenoh_roles == () and plan.child("vehicle1").zenoh_config is None  # no Zenoh
    proxy = plan.child("proxy")
    assert proxy.role is Role.PROXY and proxy.zenoh_config == Path("/secrets/router")
    # A local run: the router on a Unix socket in the private run directory (no other user can connect), or,
    # for a path too long for a socket, in this user's private directory under the temporary one.
    assert _flag(proxy.argv, "--listen") == local_router_endpoint(tmp_path / "run", plan.config.run_id)
    assert _flag(proxy.argv, "--listen").startswith("unixsock-stream/") and "--router" not in proxy.argv
    assert proxy.environment == {FAULT_STATE_ENV: str((tmp_path / "run").resolve() / FAULT_STATE_FILE)}
    assert _flag(proxy.argv, "--await") == "recorder"
    assert not (tmp_path / "run").exists()  # planned, nothing written


def test_realtime_every_participant_waits_for_the_launchers_epoch_and_the_phases_spread(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "ex2", "--mode", "realtime")
    assert plan.epoch is None
    assert {c.name for c in plan.children if _flag(c.argv, "--epoch") == EPOCH_FROM_LAUNCHER} == \
        {"proxy", "leader", *(f"follower{i}" for i in range(1, 6))}
    assert plan.ready_tokens == {"recorder": "recorder", "0": "leader", **{str(i): f"follower{i}" for i in range(1, 6)}}
    ticks = plan.config.scenario.timing.ticks_per_mpc
    assert [_flag(plan.child(f"follower{i}").argv, "--mpc-phase") for i in range(1, 6)] == \
        [str(mpc_phase(i, ticks)) for i in range(1, 6)] == ["0", "1", "2", "3", "4"]
    assert "--lockstep" not in plan.child("vehicle1").argv
    assert plan.ready_timeout_s == ready_timeout_s(5)  # simulated vehicles: no longer start timeout


def test_external_vehicles_are_not_started_and_are_waited_for_at_least_their_start_timeout(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "ex2", "--vehicles", "external", "--mode", "realtime")
    assert not plan.names(Role.VEHICLE)
    for i in range(1, 6):
        argv = plan.child(f"follower{i}").argv
        assert _flag(argv, "--vehicle") == f"udpin:0.0.0.0:{14540 + i}"  # PX4 SITL's convention
        assert _flag(argv, "--autopilot") == "px4" and "--auto-reengage" not in argv
        assert "--signing-key" not in argv  # a vehicle this launcher does not own has no key from it
        assert _flag(argv, "--start-timeout") == repr(EXTERNAL_START_TIMEOUT_S)
    assert plan.ready_timeout_s == EXTERNAL_START_TIMEOUT_S + START_SLACK_S > ready_timeout_s(5)
    given = _plan(tmp_path, "ex2", "--vehicles", "external", "--start-timeout", "120", "--mode", "realtime")
    assert _flag(given.child("follower2").argv, "--start-timeout") == "120.0"
    assert given.ready_timeout_s == 120.0 + START_SLACK_S
    simulated = _plan(tmp_path, "ex2")
    assert "--start-timeout" not in simulated.child("follower1").argv  # the follower's own default


def test_insecure_plans_no_login_and_no_signing_key(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "ex2", "--insecure", secrets={})
    assert not plan.config.secure
    assert all(c.zenoh_config is None for c in plan.children)
    assert not [c.name for c in plan.children if "--signing-key" in c.argv]
    assert plan.child("follower1").zenoh_roles == ("node1", "agent")  # the user's own credentials may still apply


def test_an_external_router_is_every_processs_router_and_keeps_the_users_credentials(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "ex1", "--router", "tcp/10.0.0.7:7447")
    assert plan.config.endpoint == "tcp/10.0.0.7:7447" and plan.config.vehicles == "plant"
    proxy = plan.child("proxy").argv
    assert _flag(proxy, "--router") == "tcp/10.0.0.7:7447" and "--listen" not in proxy
    assert {_flag(c.argv, "--router") for c in plan.children if c.role is not Role.PROXY} == {"tcp/10.0.0.7:7447"}
    # The run's logins are the embedded router's; an external one has its own (SWARM_ZENOH_CONFIG_<ID>).
    assert all(c.zenoh_config is None for c in plan.children)
    assert _flag(plan.child("follower2").argv, "--checkpoint") == str(tmp_path / "run" / "plant2.json")
    assert plan.epoch == NOW + LOCKSTEP_STARTUP_S["plant"]


def test_the_plan_is_a_value_the_same_inputs_give_the_same_plan(tmp_path: Path) -> None:
    def value(plan: Plan) -> tuple[object, ...]:
        return plan.children, plan.epoch, plan.ready_timeout_s

    assert value(_plan(tmp_path, "ex2", "--mode", "realtime")) == value(_plan(tmp_path, "ex2", "--mode", "realtime"))
    assert value(_plan(tmp_path, "ex2")) != value(_plan(tmp_path, "ex2", "--mode", "realtime"))


def test_the_banner_says_what_a_secure_run_with_external_vehicles_does_not_protect(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Secure by default covers the router and the simulated vehicles' links, not a vehicle the launcher does not
    # own: the banner must say so instead of "secure" alone (issue 19, external vehicles).
    for flags, unprotected in ((("field", "--vehicles", "external"), True), (("ex2",), False)):
        args = up.build_parser().parse_args([*flags, "--out", str(tmp_path / "run"), "--run", "r1"])
        up.announce(RunConfig.from_args(args))
        out = capsys.readouterr().out
        assert "swarm up: secure:" in out
        assert ("NOT protected" in out) == unprotected, out
        if unprotected:
            assert "udpin:0.0.0.0:14541" in out and "udpin:0.0.0.0:14545" in out


def test_placed_vehicles_start_their_own_frame_where_they_are_and_their_followers_place_them(tmp_path: Path) -> None:
    # field's [vehicles] placement = "initial_state": a simulated vehicle reports from where it starts, as a real
    # one does (its local origin), and its follower's link adds its agent's initial x, y (sim/cli/agent.py).
    field = _plan(tmp_path, "field", "--vehicles", "sim", "--mode", "realtime")
    scenario = field.config.scenario
    for spec in scenario.agents:
        north, east, down = (float(v) for v in _flag(field.child(f"vehicle{spec.id}").argv, "--init-ned").split(","))
        assert (north, east) == (0.0, 0.0) and down == -float(spec.initial_state[2])
        assert list(scenario.vehicles.local_origin_nwu_m(spec.initial_state)) == [*spec.initial_state[:2], 0.0]
    assert {float(_flag(field.child(f"vehicle{i}").argv, "--init-ned").split(",")[0]) for i in range(1, 6)} == {0.0}
    # ex2 (placement "local"): each vehicle starts at its agent's initial state in the one frame.
    ex2 = _plan(tmp_path, "ex2")
    assert ex2.config.scenario.vehicles.local_origin_nwu_m(ex2.config.scenario.agent(3).initial_state) is None
    assert _flag(ex2.child("vehicle3").argv, "--init-ned").split(",")[0] == repr(
        float(ex2.config.scenario.agent(3).initial_state[0]))
