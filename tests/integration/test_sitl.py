"""Real autopilots in the loop: short flights of PX4 SIH and ArduCopter SITL (marked ``sitl``).

Skipped with the reason unless ``PX4_SITL_BUILD`` / ``ARDUPILOT_SITL_BUILD`` name a build (deploy/field/README.md
says how to build them; CI has none). Each test starts one instance with ``swarm sitl``'s fleet, flies the
one-vehicle field template with ``swarm up --vehicles external`` and checks the bounds a short run can show
(issue 18's targets): it lifts off within 5 s of t = 0, tilts at most 15 deg until 0.5 m above its take-off
point, never goes 0.3 m below that point nor 2 m above the leader's highest, breaches no envelope, has no
fallback run longer than 2 s after t = 10 s, and is handed to the autopilot's hold at the end; also with the
resting estimator's altitude forced 1 m off (``sim.sitl.rest_offset``), up and down. The tracking
figures themselves come from ``python -m bench.sitl_tracking`` (longer runs).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported
from pymavlink import mavutil

from agents.scenario import load_scenario, resolve_scenario
from bench.sitl_tracking.metrics import follower_figures
from sim.cli.process import t0_from_output
from sim.sitl.fleet import AUTOPILOTS, SitlError, SitlFleet, resolve_build
from sim.sitl.rest_offset import offset_fleet_rest_altitude

pytestmark = [pytest.mark.sitl, pytest.mark.slow]

CASES = {
    # autopilot: (template, its hold mode's name in pymavlink, the agents' start timeout: ArduCopter has a
    # position only ~41 s after boot)
    "px4": ("field_one", "LOITER", 60.0),
    "ardupilot": ("field_ardupilot_one", "BRAKE", 120.0),
}


def _altitude_when_armed(tlog: Path) -> float:
    """The vehicle's own altitude (z up, its local frame) in the last LOCAL_POSITION_NED before its first armed
    heartbeat, from the follower's .tlog."""
    reader = mavutil.mavlink_connection(str(tlog))
    altitude = None
    while (msg := reader.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"])) is not None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            altitude = -float(msg.z)
        elif msg.get_srcComponent() == 1 and msg.autopilot != 8 and msg.base_mode & 128 and altitude is not None:
            return altitude
    raise AssertionError(f"{tlog}: no armed heartbeat after a position")


def _build_or_skip(autopilot: str) -> Path:
    try:
        return resolve_build(AUTOPILOTS[autopilot], None)
    except SitlError as exc:
        pytest.skip(f"no {autopilot} SITL build: {exc}")


@pytest.mark.parametrize(("autopilot", "rest_offset_m"), [("px4", 0.0), ("ardupilot", 0.0), ("px4", 1.0),
                                                         ("ardupilot", -1.0)])
def test_a_real_autopilot_lifts_off_flies_the_formation_and_is_held_at_the_end(
        autopilot: str, rest_offset_m: float, tmp_path: Path) -> None:
    build = _build_or_skip(autopilot)
    template, hold, start_timeout = CASES[autopilot]
    out = tmp_path / "run"
    with SitlFleet(AUTOPILOTS[autopilot], build, 1, workroot=tmp_path / "sitl") as fleet:
        rested = offset_fleet_rest_altitude(fleet, rest_offset_m)  # it raises if the estimator did not follow
        done = subprocess.run(
            [sys.executable, "-m", "sim.cli", "up", template, "--vehicles", "external", "--duration", "16",
             "--start-timeout", repr(start_timeout), "--out", str(out)],
            capture_output=True, text=True, timeout=start_timeout + 120.0, env={**os.environ, "MAVLINK20": "1"},
            check=False)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    [f] = follower_figures(out, load_scenario(resolve_scenario(template)), from_s=10.0,
                           t0_unix=t0_from_output(done.stdout))
    # The flight starts where the vehicle said it was when armed (its own LOCAL_POSITION_NED in the .tlog), not
    # where it rested when offset, nor at z = 0: SIH's EKF wanders at rest by up to 0.6 m in the ~20 s from the
    # offset to arming (+0.50 and +0.61 m measured: a check against the offset-time altitude failed 2 runs in 3
    # on correct code), and its own resting offset (-0.7 to +0.5 m) can cancel 1 m of forced offset. Within
    # 0.25 m: the wander over the ~1 s from arming to the first decision, and the lift-off's first centimetres.
    armed_at = _altitude_when_armed(out / "follower1.tlog")
    assert abs(f.take_off_altitude_m - armed_at) <= 0.25, (f, armed_at, rested)
    assert f.lift_off_s is not None and f.lift_off_s <= 5.0, f
    assert f.max_tilt_until_lift_off_deg is not None and f.max_tilt_until_lift_off_deg <= 15.0, f
    assert f.lowest_below_take_off_m <= 0.3 and f.highest_above_leader_m <= 2.0, f
    assert not f.breach and "left the safety envelope" not in (out / "logs" / "follower1.log").read_text()
    assert f.longest_fallback_after_10_s <= 2.0, f
    assert f.mode_changes and f.mode_changes[-1].split(" ", 1)[1].startswith(hold), f.mode_changes
