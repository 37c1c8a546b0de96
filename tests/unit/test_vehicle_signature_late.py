"""The simulated vehicle's signature check refuses a signed frame that waited in a queue (issue 19, item 12: a
stalled vehicle once executed a backlog of mode commands 16-20 s old), whatever the sender's clock offset."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.framing import MAX_LATE_TICKS, TICKS_PER_S, SignatureChecker

KEY = bytes(range(32))


def _signed_frame(timestamp: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 3
    mav.signing.timestamp = timestamp
    msg = mav.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def test_a_frame_far_later_than_its_streams_least_lag_is_refused_as_late() -> None:
    sender_ahead = 30 * TICKS_PER_S  # the sender's clock runs 30 s ahead of ours: that alone is no lateness
    wall = [10_000 * TICKS_PER_S]
    checker = SignatureChecker(KEY, lambda: wall[0], lambda: 0.0, wall_timestamp=lambda: wall[0])
    sent = wall[0] + sender_ahead
    assert checker.check(_signed_frame(sent), 255, 190) is None
    # 2 s later it sends again, and the frame arrives 50 ms after: fine
    wall[0] += 2 * TICKS_PER_S + 5_000
    assert checker.check(_signed_frame(sent + 2 * TICKS_PER_S), 255, 190) is None
    # a frame sent 0.5 s after that, read only now 16 s later (the vehicle was stalled): refused
    wall[0] += 16 * TICKS_PER_S
    assert checker.check(_signed_frame(sent + 2 * TICKS_PER_S + TICKS_PER_S // 2), 255, 190) == "signature_late"
    # the next fresh one is taken again
    assert checker.check(_signed_frame(wall[0] + sender_ahead), 255, 190) is None
    # just inside the bound is not late
    wall[0] += MAX_LATE_TICKS
    assert checker.check(_signed_frame(wall[0] + sender_ahead - MAX_LATE_TICKS + 100), 255, 190) is None


def test_without_a_wall_clock_only_the_spec_applies() -> None:
    own = [10_000 * TICKS_PER_S]
    checker = SignatureChecker(KEY, lambda: own[0], lambda: 0.0)
    assert checker.check(_signed_frame(own[0]), 255, 190) is None
    own[0] += 30 * TICKS_PER_S
    assert checker.check(_signed_frame(own[0] - 20 * TICKS_PER_S), 255, 190) is None  # increasing: accepted
