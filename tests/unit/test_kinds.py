"""agents.kinds: the mode and autopilot enums stand in for the old strings everywhere they travel."""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import msgpack
import pytest

from agents.kinds import Autopilot, Mode, words
from agents.scenario import load_scenario
from bridge.profiles import PROFILES, profile_for
from sim.cli.agent import build_parser as agent_parser
from sim.cli.common import MODES
from sim.sitl.fleet import AUTOPILOTS
from sim.vehicle.profiles import PROFILES as VEHICLE_PROFILES
from sim.vehicle.profiles import Dialect

ROOT = Path(__file__).resolve().parents[2]


def test_a_member_is_its_old_string_for_equality_hashing_and_every_output() -> None:
    assert Mode.LOCKSTEP == "lockstep" and Mode("realtime") is Mode.REALTIME
    assert {"lockstep": 1}[Mode.LOCKSTEP] == 1 and {Mode.REALTIME: 2}["realtime"] == 2  # old keys still work
    assert json.dumps({"mode": Mode.REALTIME, Autopilot.PX4: 1}) == '{"mode": "realtime", "px4": 1}'
    assert msgpack.unpackb(msgpack.packb({"mode": Mode.LOCKSTEP})) == {"mode": "lockstep"}
    out = io.StringIO()
    csv.writer(out).writerow([Mode.LOCKSTEP, Autopilot.ARDUPILOT])
    assert out.getvalue() == "lockstep,ardupilot\r\n"
    assert f"{Mode.LOCKSTEP}-{Autopilot.PX4}" == "lockstep-px4" and str(Autopilot.ARDUPILOT) == "ardupilot"
    assert words(Mode) == ("lockstep", "realtime") and all(type(w) is str for w in words(Mode))


def test_a_loaded_scenario_carries_the_members() -> None:
    field = load_scenario(ROOT / "deploy" / "scenarios" / "field_ardupilot.toml")
    ex1 = load_scenario(ROOT / "deploy" / "scenarios" / "ex1.toml")
    assert field.vehicles.autopilot is Autopilot.ARDUPILOT
    assert ex1.runtime.mode is Mode.LOCKSTEP and ex1.vehicles.autopilot is Autopilot.PX4


def test_a_bad_choice_is_refused_in_the_old_words(capsys: pytest.CaptureFixture[str]) -> None:
    # argparse prints the choices with repr: plain strings, not <Mode.LOCKSTEP: 'lockstep'>.
    parser = argparse.ArgumentParser(prog="p")
    parser.add_argument("--mode", choices=MODES)
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "fast"])
    assert "(choose from 'lockstep', 'realtime')" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        agent_parser().parse_args(["--id", "1", "--autopilot", "betaflight"])
    assert "(choose from 'px4', 'ardupilot')" in capsys.readouterr().err


def test_every_autopilot_has_a_link_profile_a_sitl_kind_and_a_vehicle_dialect() -> None:
    assert set(PROFILES) == set(Autopilot) == set(AUTOPILOTS)
    assert all(profile_for(a).name is a and profile_for(str(a)) is profile_for(a) for a in Autopilot)
    # The simulated vehicle imports no agents: its own words, which must be the same.
    assert words(Dialect) == words(Autopilot)
    assert {p.dialect for p in VEHICLE_PROFILES.values()} <= set(Autopilot)
