"""A hostile or confused vehicle (issue 19, item 12), against the real bridge over UDP (the scripted autopilot of
``test_bridge``): a heartbeat that turns the vehicle into another is not flown, a mode that keeps flapping is
given up, an absurd position never reaches the follower."""

from __future__ import annotations

import contextlib
import logging
import time

import numpy as np
import pytest

from bridge.health import MAX_REENGAGES
from tests.integration.test_bridge import (
    MAV,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    FakeAutopilot,
    closer,  # noqa: F401  (the fixture)
    make_pair,
    wait_for,
)


class ShapeShifter(FakeAutopilot):
    """The scripted PX4, whose heartbeats can claim another autopilot and vehicle type."""

    claimed: tuple[int, int] | None = None  # (MAV_AUTOPILOT, MAV_TYPE) once it shifts

    def _send_heartbeat(self) -> None:
        if self.claimed is None:
            super()._send_heartbeat()
            return
        autopilot, mav_type = self.claimed
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.conn.mav.heartbeat_send(mav_type, autopilot, base, self.custom_mode, MAV.MAV_STATE_ACTIVE)


def test_a_vehicle_that_turns_into_another_is_not_flown(closer: contextlib.ExitStack,  # noqa: F811
                                                        caplog: pytest.LogCaptureFixture) -> None:
    link, fake = make_pair(closer)
    fake.close()  # replaced by one that can shift, on the same port
    port = int(link.settings.url.rsplit(":", 1)[1])
    fake = ShapeShifter(port, params={"MPC_THR_HOVER": (0.42, MAV.MAV_PARAM_TYPE_REAL32)})
    closer.callback(fake.close)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    link.command(np.zeros(4))
    assert wait_for(lambda: link.status()["streaming"], 2.0)
    caplog.set_level(logging.ERROR)
    fake.claimed = (MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, MAV.MAV_TYPE_FIXED_WING)  # "a fixed-wing ArduPilot" now
    shifted_s = time.monotonic()
    # Its heartbeats are not our vehicle's: after the heartbeat timeout the link declares it lost and stops.
    assert wait_for(lambda: link.status()["lost"], link.settings.heartbeat_timeout_s + 2.0)
    for _ in range(5):
        link.command(np.array([0.5, 0.0, 0.0, 0.0]))  # the follower keeps commanding: nothing is sent
        time.sleep(0.1)
    lost_s = time.monotonic()
    time.sleep(0.3)
    assert not fake.messages("SET_ATTITUDE_TARGET", since_s=lost_s)
    status = link.status()
    assert status["identity_changed"] >= 2 and status["mode"] != "UNKNOWN"
    said = [r.getMessage() for r in caplog.records if "says another vehicle" in r.getMessage()]
    assert said and "MAV_AUTOPILOT 12 -> 3" in said[0] and "MAV_TYPE 2 -> 1" in said[0]
    assert len(said) <= 2, said  # said once (and at 10), not per heartbeat
    assert lost_s - shifted_s < link.settings.heartbeat_timeout_s + 2.5


def test_a_mode_that_keeps_flapping_is_given_up_after_the_limit(closer: contextlib.ExitStack,  # noqa: F811
                                                                caplog: pytest.LogCaptureFixture) -> None:
    link, fake = make_pair(closer, auto_reengage=True)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    caplog.set_level(logging.ERROR)
    for flap in range(MAX_REENGAGES + 1):
        fake.custom_mode = PX4_AUTO_LOITER  # taken away again (a failing autopilot, a GCS)
        assert wait_for(lambda: link.status()["needs_reengage"], 2.0), flap
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline and not link.status()["engaged"] and not link.status()["reengage_gave_up"]:
            link.command(np.zeros(4))
            time.sleep(0.1)
    status = link.status()
    assert status["reengage_gave_up"] and str(MAX_REENGAGES) in status["reengage_gave_up"]
    assert not status["engaged"] and fake.custom_mode == PX4_AUTO_LOITER  # left to the autopilot
    # one DO_SET_MODE to engage, one per allowed re-engage, none after giving up
    modes = [m for _, m in fake.commands(MAV.MAV_CMD_DO_SET_MODE) if m.param2 == 6.0]
    assert len(modes) == 1 + MAX_REENGAGES
    for _ in range(30):
        link.command(np.zeros(4))
        time.sleep(0.1)
    assert len([m for _, m in fake.commands(MAV.MAV_CMD_DO_SET_MODE) if m.param2 == 6.0]) == 1 + MAX_REENGAGES
    assert sum("re-engage given up" in r.getMessage() for r in caplog.records) == 1
    assert fake.custom_mode != PX4_OFFBOARD


def test_an_absurd_position_never_reaches_the_follower(closer: contextlib.ExitStack) -> None:  # noqa: F811
    link, fake = make_pair(closer)
    link.start(timeout_s=10.0)
    assert wait_for(lambda: link.state() is not None, 2.0)
    good = link.state()
    before = link.status()["malformed"]
    fake.position_ned = ((1e9, 0.0, -3.0), (0.1, 0.2, -0.3))  # well-formed, finite, absurd
    assert wait_for(lambda: link.status()["malformed"] >= before + 10, 2.0)
    time.sleep(0.5)
    state = link.state()
    assert state is None or np.allclose(state, good), state  # the last plausible sample, then none: never 1e9
    fake.position_ned = ((1.0, 2.0, -3.0), (0.0, 0.0, 500.0))  # a 500 m/s multicopter
    time.sleep(0.3)
    state = link.state()
    assert state is None or np.all(np.abs(state[3:]) < 100.0), state
    fake.position_ned = ((1.0, 2.0, -3.0), (0.1, 0.2, -0.3))  # plausible again: taken
    assert wait_for(lambda: (s := link.state()) is not None and abs(s[0] - 1.0) < 1e-6, 2.0)
