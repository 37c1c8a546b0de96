"""The command lines: one definition per run flag, the scenario's defaults, and every scenario key read.

Each process command (`swarm up|agent|leader|proxy|recorder`) takes the same run flags with the same defaults
(``sim.cli.common``); the scenario's ``[runtime]`` and ``[vehicles]`` keys and ``agents[*].vehicle_url`` are
what those defaults come from, so changing a key changes what the command does.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path
from typing import Any

import pytest

from agents.errors import RouterUnreachable, ScenarioError
from agents.kinds import Mode
from agents.scenario import BUILTIN_SCENARIO_DIR, parse_scenario, resolve_scenario
from sim.cli import agent, dispatch, leader, proxy, recorder, up
from sim.cli.common import DEFAULT_RUN, resolve_run, run_command
from sim.cli.plan import Plan, RunConfig, plan_run

ROOT_DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "scenarios"

PROCESS_PARSERS = {
    "agent": (agent.build_parser, ["--id", "1"]),
    "leader": (leader.build_parser, []),
    "proxy": (proxy.build_parser, []),
    "recorder": (recorder.build_parser, ["--out", "x"]),
}

CALLS: list[list[str]] = []


def _recording_command(argv: list[str]) -> int:
    CALLS.append(list(argv))
    return 0


def test_a_global_option_before_a_pass_through_command_is_handed_on(monkeypatch: pytest.MonkeyPatch) -> None:
    # `swarm --log-level DEBUG status` died with AttributeError: the dispatcher took DEBUG for the command.
    monkeypatch.setitem(dispatch.PASSTHROUGH, "status", f"{__name__}:_recording_command")
    monkeypatch.setitem(dispatch.PASSTHROUGH, "leader", f"{__name__}:_recording_command")
    CALLS.clear()
    assert dispatch.main(["--log-level", "DEBUG", "status", "--json"]) == 0
    assert dispatch.main(["--log-level", "DEBUG", "leader", "--scenario", "ex1"]) == 0
    assert CALLS == [["--json"], ["--log-level", "DEBUG", "--scenario", "ex1"]]


def test_a_command_error_is_one_line_not_a_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    def unreachable() -> int:
        raise RouterUnreachable("cannot reach the Zenoh router at tcp/127.0.0.1:1: Unable to connect")

    assert run_command("swarm leader", unreachable) == 2
    err = capsys.readouterr().err
    assert err == "swarm leader: error: cannot reach the Zenoh router at tcp/127.0.0.1:1: Unable to connect\n"


@pytest.mark.parametrize("command", sorted(PROCESS_PARSERS))
def test_every_process_command_takes_a_scenario_name_and_the_same_defaults(command: str) -> None:
    build, extra = PROCESS_PARSERS[command]
    args = build().parse_args(["--scenario", "ex2", *extra])
    assert args.run == DEFAULT_RUN
    options = resolve_run(args)
    assert options.scenario.name == "ex2"
    # The scenario's [runtime] and [timing] values, the same in every command.
    assert (options.mode, options.prefix, options.router) == ("lockstep", "swarm", "tcp/127.0.0.1:7447")
    assert options.duration_s == options.scenario.timing.duration_s


def test_up_takes_the_same_run_flags() -> None:
    args = up.build_parser().parse_args([])
    assert args.scenario == "ex2" and args.mode is None and args.prefix is None and args.router is None


def _scenario_file(tmp_path: Path, name: str = "ex2", **tables: dict[str, Any]) -> Path:
    """A copy of a built-in scenario with some tables' keys replaced (written as TOML by hand: no writer)."""
    text = (BUILTIN_SCENARIO_DIR / f"{name}.toml").read_text()
    data = tomllib.loads(text)
    for table, values in tables.items():
        data.setdefault(table, {}).update(values)
    path = tmp_path / f"{name}-changed.toml"
    path.write_text(_to_toml(data))
    parse_scenario(tomllib.loads(path.read_text()))  # still a valid scenario
    return path


def _to_toml(data: dict[str, Any]) -> str:
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        raise TypeError(v)

    lines: list[str] = []

    def table(prefix: str, body: dict[str, Any]) -> None:
        scalars = {k: v for k, v in body.items() if not isinstance(v, dict) and not _is_table_list(v)}
        if prefix:
            lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {value(v)}" for k, v in scalars.items())
        for k, v in body.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)
            elif _is_table_list(v):
                for item in v:
                    lines.append(f"[[{prefix + '.' if prefix else ''}{k}]]")
                    lines.extend(f"{ik} = {value(iv)}" for ik, iv in item.items())

    table("", data)
    return "\n".join(lines) + "\n"


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def test_runtime_keys_are_the_defaults_of_every_process(tmp_path: Path) -> None:
    path = _scenario_file(tmp_path, runtime={"mode": "realtime", "key_prefix": "fleet7",
                                             "listen": "tcp/127.0.0.1:17447"})
    for command, (build, extra) in PROCESS_PARSERS.items():
        options = resolve_run(build().parse_args(["--scenario", str(path), *extra]))
        assert (options.mode, options.prefix, options.router) == ("realtime", "fleet7", "tcp/127.0.0.1:17447"), \
            command
    config = _config([str(path), "--out", str(tmp_path / "run")])
    assert config.endpoint == "tcp/127.0.0.1:17447" and config.keys.root.startswith("fleet7/")
    assert config.mode == "realtime"
    # A flag still wins over the scenario.
    options = resolve_run(leader.build_parser().parse_args(["--scenario", str(path), "--prefix", "p", "--mode",
                                                             "lockstep", "--router", "tcp/127.0.0.1:1"]))
    assert (options.mode, options.prefix, options.router) == ("lockstep", "p", "tcp/127.0.0.1:1")


def _config(argv: list[str]) -> RunConfig:
    return RunConfig.from_args(up.build_parser().parse_args(argv))


def _plan(argv: list[str]) -> Plan:
    """`swarm up argv`'s plan, with this run's secrets written (under --out) as `swarm up` writes them."""
    config = _config(argv)
    return plan_run(config, up.write_secrets(config), now=0.0)


def _follower_argv(plan: Plan, agent_id: int) -> list[str]:
    return list(plan.child(f"follower{agent_id}").argv)


def _vehicles(plan: Plan) -> list[str]:
    return sorted(c.name for c in plan.children if c.name.startswith("vehicle"))


def _flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def test_vehicles_kind_picks_what_swarm_up_flies(tmp_path: Path) -> None:
    for kind in ("sim", "plant", "external"):
        path = _scenario_file(tmp_path, vehicles={"kind": kind, "autopilot": "ardupilot"})
        plan = _plan([str(path), "--out", str(tmp_path / kind)])
        argv = _follower_argv(plan, 2)
        vehicles = _vehicles(plan)
        assert plan.config.vehicles == kind
        if kind == "sim":
            assert len(vehicles) == 5 and _flag(argv, "--vehicle", ).startswith("udpin:127.0.0.1:")
            assert "--auto-reengage" in argv
            assert _flag(list(plan.child("vehicle2").argv), "--profile") == "ideal"
        elif kind == "plant":
            assert not vehicles and _flag(argv, "--vehicle") is None
            assert _flag(argv, "--checkpoint") == str(tmp_path / kind / "plant2.json")
        else:
            # No vehicle processes; PX4 SITL's port convention; the scenario's autopilot; never re-engaged.
            assert not vehicles and _flag(argv, "--vehicle") == "udpin:0.0.0.0:14542"
            assert _flag(argv, "--autopilot") == "ardupilot" and "--auto-reengage" not in argv


def test_an_agents_vehicle_url_is_its_vehicle_in_swarm_up_and_swarm_agent(tmp_path: Path) -> None:
    data = tomllib.loads((BUILTIN_SCENARIO_DIR / "ex2.toml").read_text())
    data["agents"][2]["vehicle_url"] = "udpin:0.0.0.0:24003"
    data["vehicles"]["kind"] = "external"
    path = tmp_path / "urls.toml"
    path.write_text(_to_toml(data))
    plan = _plan([str(path), "--out", str(tmp_path / "run")])
    assert _flag(_follower_argv(plan, 3), "--vehicle") == "udpin:0.0.0.0:24003"
    assert _flag(_follower_argv(plan, 1), "--vehicle") == "udpin:0.0.0.0:14541"

    args = agent.build_parser().parse_args(["--id", "3", "--scenario", str(path)])
    scenario = resolve_run(args).scenario
    link = agent.vehicle_link(args, scenario, scenario.agent(3), "realtime")
    try:
        assert type(link).__name__ == "MavlinkVehicleLink"
        assert link.settings.url == "udpin:0.0.0.0:24003"  # type: ignore[attr-defined]
    finally:
        link.close()
    args = agent.build_parser().parse_args(["--id", "1", "--scenario", str(path)])
    link = agent.vehicle_link(args, scenario, scenario.agent(1), "realtime")
    try:
        assert type(link).__name__ == "PlantLink"  # no URL anywhere: the in-process plant
    finally:
        link.close()


def test_results_of_a_scenario_named_to_escape_runs_are_refused(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    data = tomllib.loads((BUILTIN_SCENARIO_DIR / "ex1.toml").read_text())
    data["name"] = "../../.."
    path = tmp_path / "escape.toml"
    path.write_text(_to_toml(data))
    with pytest.raises(Exception, match="outside runs/"):
        _config([str(path)])


def test_a_scenario_name_or_path_resolves_and_an_unknown_name_says_which_exist() -> None:
    assert resolve_scenario("ex2") == BUILTIN_SCENARIO_DIR / "ex2.toml"
    with pytest.raises(ScenarioError, match=r"no scenario named 'ex9' \(built-in: ex1, ex2"):
        resolve_scenario("ex9")


def test_the_dispatcher_knows_every_command_module() -> None:
    import importlib

    for command, target in dispatch.PASSTHROUGH.items():
        module, _, function = target.partition(":")
        assert callable(getattr(importlib.import_module(module), function)), command
    # The parser offers exactly reproduce and the pass-through commands (`swarm --help` lists what main runs),
    # and a global --log-level is only handed on to a command main dispatches.
    [commands] = [a for a in dispatch.build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(commands.choices) == {"reproduce", *dispatch.PASSTHROUGH}
    assert set(dispatch.TAKES_LOG_LEVEL) <= set(dispatch.PASSTHROUGH)


def test_vehicles_profile_is_the_simulated_vehicles_response(tmp_path: Path) -> None:
    path = _scenario_file(tmp_path, vehicles={"profile": "px4", "attitude_lag_s": 0.05})
    argv = list(_plan([str(path), "--out", str(tmp_path / "run")]).child("vehicle1").argv)
    assert _flag(argv, "--profile") == "px4" and _flag(argv, "--attitude-lag-s") == "0.05"
    plan = _plan([str(path), "--vehicle-profile", "ardupilot", "--out", str(tmp_path / "run2")])
    assert _flag(list(plan.child("vehicle1").argv), "--profile") == "ardupilot"


def test_the_field_scenario_defaults_every_process_to_realtime_on_external_vehicles(tmp_path: Path) -> None:
    # deploy/field/ starts every process with --scenario field.toml: by hand, without --mode, all are realtime.
    for command, (build, extra) in PROCESS_PARSERS.items():
        assert resolve_run(build().parse_args(["--scenario", "field", *extra])).mode == "realtime", command
    assert (ROOT_DEPLOY / "field.toml").resolve() == (BUILTIN_SCENARIO_DIR / "field.toml").resolve()
    plan = _plan(["field", "--out", str(tmp_path / "run")])
    argv = _follower_argv(plan, 4)
    assert not _vehicles(plan)
    assert _flag(argv, "--vehicle") == "udpin:0.0.0.0:14544" and _flag(argv, "--mode") == "realtime"


def test_the_old_links_flag_still_sets_the_routing_and_says_what_replaced_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    def routing(*flags: str) -> str | None:
        return agent.build_parser().parse_args(["--id", "1", "--scenario", "ex2", *flags]).routing

    assert routing("--routing", "direct") == "direct"
    assert routing("--links", "direct") == "direct"
    assert "--links is deprecated: use --routing" in capsys.readouterr().err
    assert routing() is None  # the scenario's, then


def test_a_realtime_followers_mpc_has_the_scenarios_time_budget_and_a_lockstep_one_none() -> None:
    # Realtime: a solve over [mpc] time_budget_s of CPU falls back to Lemma 1 ('timeout'); lockstep must be the
    # same on any machine, so its solves have no budget (only the iteration limit).
    scenario = resolve_run(agent.build_parser().parse_args(["--id", "1", "--scenario", "ex2"])).scenario
    realtime = agent.follower_core(scenario, 1, Mode.REALTIME).mpc
    assert realtime.time_budget_s == scenario.mpc.time_budget_s and realtime.time_budget_s > 0.0
    assert agent.follower_core(scenario, 1, Mode.LOCKSTEP).mpc.time_budget_s is None


def test_the_safety_envelope_and_the_altitude_floor_come_from_the_scenario(tmp_path: Path) -> None:
    from agents.follower_core import FollowerCore

    data = tomllib.loads((BUILTIN_SCENARIO_DIR / "ex2.toml").read_text())
    data["agents"][0]["vehicle_url"] = "udpin:0.0.0.0:24001"
    data["vehicles"].update(max_altitude_m=12.0, max_tilt_deg=40.0)
    data.setdefault("mpc", {})["min_altitude_m"] = -0.5
    path = tmp_path / "envelope.toml"
    path.write_text(_to_toml(data))
    args = agent.build_parser().parse_args(["--id", "1", "--scenario", str(path)])
    scenario = resolve_run(args).scenario
    link = agent.vehicle_link(args, scenario, scenario.agent(1), "realtime")
    try:
        settings = link.settings  # type: ignore[attr-defined]
        assert (settings.max_altitude_m, settings.max_tilt_deg, settings.max_distance_m) == (12.0, 40.0, 100.0)
    finally:
        link.close()
    assert FollowerCore(scenario, 1).mpc.min_altitude_m == -0.5
    default = resolve_run(agent.build_parser().parse_args(["--id", "1", "--scenario", "ex2"])).scenario
    assert FollowerCore(default, 1).mpc.min_altitude_m is None  # the paper's example: no floor
    data["vehicles"]["max_tilt_deg"] = 120.0
    path.write_text(_to_toml(data))
    with pytest.raises(ScenarioError, match=r"max_tilt_deg.*\(0, 90\]"):
        resolve_run(agent.build_parser().parse_args(["--id", "1", "--scenario", str(path)]))
