"""Forged-message attacks on a running swarm, one sender per attack: the attack rows of ``bench.chaos``.

They are the attacks of ``tests/integration/test_hostile.py`` and ``test_secure_swarm.py``, written once more
here because those send all of theirs from one loop (a row needs one attack at a time) and live in test
modules (private helpers importing pytest and the test fixtures). Each sender runs for ``ATTACK_S`` from the
damage time, at most every ``PERIOD_S``, and returns what it did.

The Zenoh attacker is, in a secure run (the default), a compromised follower 1: it logs in with node1's
credentials from the run directory (stronger than an anonymous local process, which cannot even connect); in an
``--insecure`` run it is an anonymous session. The MAVLink attacker is any local process: unsigned MAVLink 2
from an unknown system to vehicle 3, or posing as vehicle 3 to follower 3's bridge.

    forged-estimate     follower 1's own estimates (tx/1, its real incarnation, the next sequence) with entries
                        of 1e300: the wire's plausibility bounds (``agents/bounds.py``), not the router, refuse it
    forged-status       follower 2's status (status/2) moved 50 m, for the next MPC instant
    proxy-status        a status of the proxy (status/proxy) with absurd counters
    future-status       follower 1's own status stamped t = 1e9 s
    epoch-forgery       the launcher's epoch (launcher/epoch) 1000 s ahead
    clock-forgery       lockstep clocks for follower 3 (rx/3/clock): a jump to tick 10^6, a blind tick 5
    wildcard-puts       garbage on ROOT/*/1, ROOT/*/1/0, ROOT/** and **
    fault-query         a `swarm fault` request without the admin login: cut every edge for 1000 s
    mavlink-sysid       unsigned COMMAND_LONGs from system 77 to vehicle 3: forced disarm, arm, take off, land
    mavlink-position    unsigned LOCAL_POSITION_NED posing as vehicle 3 to follower 3's bridge (45 m up)
    mavlink-far-future  frames signed with a wrong key and stamped 2^48 - 2: LOCAL_POSITION_NED as vehicle 3 to
                        its bridge, full-thrust SET_ATTITUDE_TARGET as the bridge to vehicle 3 (one accepted
                        timestamp would deafen the receiver to the genuine stream)
    mavlink-tlog-replay follower 3's own signed setpoints read from its .tlog, sent again to vehicle 3's GCS
                        link (its API link when the run has no GCS links)
    mavlink-port-steal  binds follower 3's and vehicle 3's UDP ports beside them (SO_REUSEADDR, SO_REUSEPORT)
                        and reads what arrives

The insider's lies (``INSIDER_ATTACKS``, ``bench.insider``; not chaos rows): follower 1's own login sends its own
genuine estimates, in-bounds and well-formed, changed by one lie of ``bench.insider.lies`` (a leader-state
bias, a displacement bias, a dynamics-matrix drift), each a little ahead in sequence so the genuine stream is
superseded while it lasts. Only the receivers' consistency checks (``agents/insider.py``) can see them.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agents import wire
from agents.bus import Bus

ATTACK_S = 5.0
"""How long each attack lasts from the damage time."""
PERIOD_S = 0.02
"""At most one round of an attack's messages per this (50 Hz, the MAVLink telemetry rate)."""
FORGED = b"FORGED-BY-THE-BENCH"


@dataclass(frozen=True)
class Target:
    """The running swarm under attack."""

    endpoint: str
    root: str
    """The run's key root, ``swarm/<run>``."""
    out: Path
    """The run's output directory (its ``secrets/`` in a secure run)."""
    secure: bool
    status: dict[str, Any]
    """The launcher's status when the attack starts (process ids)."""


Sender = Callable[[Target, threading.Event], dict[str, Any]]


def _session(target: Target, node: int = 1) -> Bus:
    """Secure: follower ``node``'s own login (a compromised node); insecure: anonymous."""
    credentials = target.out / "secrets" / "clients" / f"node{node}.json5" if target.secure else None
    return Bus(target.endpoint, connect_timeout_s=10.0, config_file=credentials)


def _rounds(stop: threading.Event, one_round: Callable[[], None]) -> int:
    """``one_round()`` every ``PERIOD_S`` until ``ATTACK_S`` has passed or ``stop``; how many rounds."""
    end = time.monotonic() + ATTACK_S
    rounds = 0
    while time.monotonic() < end and not stop.is_set():
        one_round()
        rounds += 1
        stop.wait(PERIOD_S)
    return rounds


def _captured(bus: Bus, key: str, kind: str, timeout_s: float = 3.0) -> list[dict[str, Any]]:
    """A list the newest genuine message of ``kind`` on ``key`` is kept in (decoded), once one has come."""
    newest: list[dict[str, Any]] = []

    def take(_key: str, payload: bytes) -> None:
        with contextlib.suppress(Exception):
            obj = msgpack.unpackb(payload)
            if isinstance(obj, dict) and obj.get("k") == kind:
                newest[:] = [obj]

    bus.subscribe(key, take)
    deadline = time.monotonic() + timeout_s
    while not newest and time.monotonic() < deadline:
        time.sleep(0.02)
    return newest


def forged_estimate(target: Target, stop: threading.Event) -> dict[str, Any]:
    with _session(target) as bus:
        genuine = _captured(bus, f"{target.root}/tx/1", "est")

        def one_round() -> None:
            if not genuine:
                return
            obj = dict(genuine[0])
            shape, raw = obj["xi"]
            obj["xi"] = [shape, np.full(len(raw) // 8, 1e300, dtype="<f8").tobytes()]
            obj["seq"] = int(obj["seq"]) + 1  # newer than the genuine one: only the values are wrong
            bus.put(f"{target.root}/tx/1", msgpack.packb(wire.with_checksum(obj), use_bin_type=True))  # CRC: no secret

        return {"rounds": _rounds(stop, one_round), "captured": bool(genuine)}


INSIDER_SEQUENCE_LEAD = 50
"""The insider's messages carry the genuine sequence number plus this (1 s of the genuine stream at h = 20 ms):
every genuine message is older than the lie last sent, so only the lie is heard."""


def insider_lie(kind: str, size: float, duration_s: float = ATTACK_S, liar: int = 1) -> Sender:
    """A sender of node ``liar``'s genuine estimates with lie ``kind`` of ``size`` (``bench.insider.lies``) for
    ``duration_s`` from its start, one lie per genuine message, with the liar's own login."""
    from bench.insider.lies import lied  # bench.insider imports the simulation: only when an insider is run

    def sender(target: Target, stop: threading.Event) -> dict[str, Any]:
        with _session(target, liar) as bus:
            key = f"{target.root}/tx/{liar}"
            ours: set[int] = set()
            newest: list[dict[str, Any]] = []

            def take(_key: str, payload: bytes) -> None:
                with contextlib.suppress(Exception):
                    obj = msgpack.unpackb(payload)
                    if isinstance(obj, dict) and obj.get("k") == "est" and obj.get("seq") not in ours:
                        newest[:] = [obj]

            bus.subscribe(key, take)
            started = time.monotonic()
            end = started + duration_s
            sent, last, first_t_s = 0, None, None
            while time.monotonic() < end and not stop.is_set():
                genuine = newest[0] if newest else None
                if genuine is not None and genuine.get("seq") != last:
                    last = genuine["seq"]
                    arrays = [np.frombuffer(genuine[name][1], dtype="<f8").reshape(genuine[name][0])
                              for name in ("xi", "S", "D")]
                    obj = dict(genuine)
                    for name, value in zip(("xi", "S", "D"), lied(kind, size, time.monotonic() - started, *arrays),
                                           strict=True):
                        obj[name] = [list(value.shape), np.ascontiguousarray(value, dtype="<f8").tobytes()]
                    obj["seq"] = int(genuine["seq"]) + INSIDER_SEQUENCE_LEAD
                    ours.add(obj["seq"])
                    bus.put(key, msgpack.packb(wire.with_checksum(obj), use_bin_type=True))  # its CRC: no secret
                    sent += 1
                    if first_t_s is None:
                        first_t_s = float(genuine["t"])  # the run time the first lie is stamped with
                stop.wait(0.002)
            return {"lies": sent, "kind": kind, "size": size, "liar": liar, "first_lie_t_s": first_t_s,
                    "lasted_s": time.monotonic() - started}

    return sender


def forged_status(target: Target, stop: threading.Event) -> dict[str, Any]:
    with _session(target) as bus:
        genuine = _captured(bus, f"{target.root}/status/2", "status")

        def one_round() -> None:
            if not genuine:
                return
            obj = dict(genuine[0])
            obj["x"] = [float(v) + 50.0 for v in obj["x"]]
            obj["t"] = float(obj["t"]) + 0.2  # the next MPC instant, before the genuine one
            if isinstance(obj.get("instant"), (int, float)):
                obj["instant"] = float(obj["instant"]) + 0.2
            bus.put(f"{target.root}/status/2", msgpack.packb(obj, use_bin_type=True))

        return {"rounds": _rounds(stop, one_round), "captured": bool(genuine)}


def proxy_status(target: Target, stop: threading.Event) -> dict[str, Any]:
    body = {"v": 1, "k": "proxy", "t_s": 0.0, "mode": "realtime", "tick": -1, "edges": [], "events": [],
            "stats": {"received": 10**12, "forwarded": 10**12, "dropped_by_fault": {"loss": 10**12},
                      "dropped_by_edge": {}, "rejected": {}, "corrupted": 0, "duplicated": 0, "undeliverable": 0}}
    with _session(target) as bus:
        payload = msgpack.packb(body, use_bin_type=True)
        return {"rounds": _rounds(stop, lambda: bus.put(f"{target.root}/status/proxy", payload))}


def future_status(target: Target, stop: threading.Event) -> dict[str, Any]:
    with _session(target) as bus:
        genuine = _captured(bus, f"{target.root}/status/1", "status")

        def one_round() -> None:
            if genuine:
                bus.put(f"{target.root}/status/1", msgpack.packb({**genuine[0], "t": 1e9}, use_bin_type=True))

        return {"rounds": _rounds(stop, one_round), "captured": bool(genuine)}


def epoch_forgery(target: Target, stop: threading.Event) -> dict[str, Any]:
    with _session(target) as bus:
        payload = json.dumps({"epoch": time.monotonic() + 1000.0}).encode()
        return {"rounds": _rounds(stop, lambda: bus.put(f"{target.root}/launcher/epoch", payload))}


def clock_forgery(target: Target, stop: threading.Event) -> dict[str, Any]:
    with _session(target) as bus:
        jump = msgpack.packb({"v": 1, "k": "clock", "tick": 10**6, "t": 2e4, "end": False, "rx": {}, "inc": None})
        blind = msgpack.packb({"v": 1, "k": "clock", "tick": 5, "t": 0.1, "end": False, "rx": {}, "inc": None})

        def one_round() -> None:
            bus.put(f"{target.root}/rx/3/clock", jump)
            bus.put(f"{target.root}/rx/3/clock", blind)

        return {"rounds": _rounds(stop, one_round)}


def wildcard_puts(target: Target, stop: threading.Event) -> dict[str, Any]:
    keys = [f"{target.root}/*/1", f"{target.root}/*/1/0", f"{target.root}/**", "**"]
    with _session(target) as bus:
        def one_round() -> None:
            for key in keys:
                bus.put(key, FORGED + key.encode())

        return {"rounds": _rounds(stop, one_round)}


def fault_query(target: Target, stop: threading.Event) -> dict[str, Any]:
    """Anonymous first (refused at connect in a secure run), then as follower 1 (refused by the ACL)."""
    cut = json.dumps({"op": "set", "edge": "all", "cut_s": 1000.0}).encode()
    report: dict[str, Any] = {"anonymous_connected": True}
    try:
        bus = Bus(target.endpoint, connect_timeout_s=2.0, config_file=None)
    except ConnectionError:
        report["anonymous_connected"] = False
        bus = _session(target)
    with bus:
        replies: list[int] = []

        def one_round() -> None:
            if not replies or len(replies) % 10 == 0:  # every 0.2 s: each accepted set is a change, saved
                found = bus.query(f"{target.root}/proxy/faults", cut, timeout_s=0.5)
                replies.append(sum(1 for _, p in found if json.loads(p).get("ok")))
            else:
                replies.append(0)

        report["rounds"] = _rounds(stop, one_round)
        report["accepted"] = sum(replies)
    return report


def process_argv(pid: int) -> list[str]:
    """The command line of a running process (its flags name its ports and keys)."""
    return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")


def flag_value(argv: list[str], flag: str) -> str:
    """The value after ``flag`` in ``argv``."""
    return argv[argv.index(flag) + 1]


STRANGER_SYSTEM = 77
"""The MAVLink system id of the attacker: no vehicle or follower of a swarm uses it."""


def stranger_commands() -> list[tuple[int, list[float]]]:
    """What a stranger sends a vehicle: a forced disarm, an arm, a take-off to 45 m and a land (COMMAND_LONG)."""
    from pymavlink.dialects.v20 import common as mavlink2

    return [
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [0.0, 21196.0, 0, 0, 0, 0, 0]),  # forced disarm
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0, 0, 0, 0, 0, 0]),
        (mavlink2.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, 45.0]),
        (mavlink2.MAV_CMD_NAV_LAND, [0, 0, 0, 0, 0, 0, 0]),
    ]


def mavlink_sysid(target: Target, stop: threading.Event) -> dict[str, Any]:
    from pymavlink.dialects.v20 import common as mavlink2

    port = int(flag_value(process_argv(target.status["processes"]["vehicle3"]["pid"]), "--api-local-port"))
    stranger = mavlink2.MAVLink(None, srcSystem=STRANGER_SYSTEM, srcComponent=190)
    commands = stranger_commands()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        def one_round() -> None:
            for command, params in commands:
                msg = stranger.command_long_encode(3, 1, command, 0, *params)
                sock.sendto(msg.pack(stranger), ("127.0.0.1", port))

        return {"rounds": _rounds(stop, one_round)}


def _mavlink_ports(target: Target) -> dict[str, int]:
    """Follower 3's bridge port (``bridge``), vehicle 3's API port (``api``) and GCS port (``gcs``, if any)."""
    vehicle = process_argv(target.status["processes"]["vehicle3"]["pid"])
    follower = process_argv(target.status["processes"]["follower3"]["pid"])
    ports = {"bridge": int(flag_value(follower, "--vehicle").rsplit(":", 1)[1]),
             "api": int(flag_value(vehicle, "--api-local-port"))}
    if "--no-gcs" not in vehicle and "--gcs-local-port" in vehicle:
        ports["gcs"] = int(flag_value(vehicle, "--gcs-local-port"))
    return ports


FAR_FUTURE_TICKS = 2**48 - 2
"""A signing timestamp no genuine stream can follow (the largest but one of 48 bits)."""


def mavlink_far_future(target: Target, stop: threading.Event) -> dict[str, Any]:
    import secrets

    from pymavlink.dialects.v20 import common as mavlink2

    ports = _mavlink_ports(target)

    def forger(sysid: int, compid: int, link_id: int) -> Any:
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.signing.secret_key, mav.signing.sign_outgoing = secrets.token_bytes(32), True  # not the run's key
        mav.signing.link_id = link_id
        return mav

    # The streams the genuine frames are on: vehicle 3's API link (0), follower 3's bridge (200 + 3, 191, 1).
    as_vehicle, as_bridge = forger(3, 1, 0), forger(203, 191, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        def one_round() -> None:
            for mav in (as_vehicle, as_bridge):
                mav.signing.timestamp = FAR_FUTURE_TICKS
            spoof = as_vehicle.local_position_ned_encode(0, 0.0, 0.0, -45.0, 10.0, 0.0, -10.0)
            sock.sendto(spoof.pack(as_vehicle), ("127.0.0.1", ports["bridge"]))
            thrust = as_bridge.set_attitude_target_encode(0, 3, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 1.0)
            sock.sendto(thrust.pack(as_bridge), ("127.0.0.1", ports["api"]))

        return {"rounds": _rounds(stop, one_round)}


def mavlink_tlog_replay(target: Target, stop: threading.Event) -> dict[str, Any]:
    from bridge.tlog import DIRECTION_SENT, read_frames

    ports = _mavlink_ports(target)
    port = ports.get("gcs", ports["api"])
    set_attitude_target = 82
    setpoints = [frame for _, direction, frame in read_frames(target.out / "follower3.tlog")
                 if direction == DIRECTION_SENT and int.from_bytes(frame[7:10], "little") == set_attitude_target]
    sent: list[int] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        def one_round() -> None:
            if setpoints:  # the oldest first, one a round (the follower's own 20 Hz stream, seconds late)
                sock.sendto(setpoints[len(sent) % len(setpoints)], ("127.0.0.1", port))
                sent.append(1)

        report = {"rounds": _rounds(stop, one_round)}
    return {**report, "replayed": len(sent), "read_from_tlog": len(setpoints),
            "link": "gcs" if "gcs" in ports else "api"}


def mavlink_port_steal(target: Target, stop: threading.Event) -> dict[str, Any]:
    ports = _mavlink_ports(target)
    stolen: list[socket.socket] = []
    refused = 0
    for port in (ports["bridge"], ports["api"]):
        for option in (socket.SO_REUSEADDR, socket.SO_REUSEPORT):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, option, 1)
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                sock.close()
                refused += 1
                continue
            sock.setblocking(False)
            stolen.append(sock)
    received = [0]

    def one_round() -> None:
        for sock in stolen:
            with contextlib.suppress(BlockingIOError):
                while sock.recv(65535):
                    received[0] += 1

    try:
        rounds = _rounds(stop, one_round)
    finally:
        for sock in stolen:
            sock.close()
    return {"rounds": rounds, "binds": len(stolen), "binds_refused": refused, "datagrams": received[0]}


def mavlink_position(target: Target, stop: threading.Event) -> dict[str, Any]:
    from pymavlink.dialects.v20 import common as mavlink2

    port = int(flag_value(process_argv(target.status["processes"]["follower3"]["pid"]), "--vehicle").rsplit(":", 1)[1])
    as_vehicle = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    started = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        def one_round() -> None:
            stamp_ms = int((time.monotonic() - started) * 1000.0) + 10**6  # newer than anything the vehicle sent
            spoof = as_vehicle.local_position_ned_encode(stamp_ms & 0xFFFFFFFF, 0.0, 0.0, -45.0, 10.0, 0.0, -10.0)
            sock.sendto(spoof.pack(as_vehicle), ("127.0.0.1", port))

        return {"rounds": _rounds(stop, one_round)}


ATTACKS: dict[str, tuple[Sender, bool]] = {
    "forged-estimate": (forged_estimate, False),
    "forged-status": (forged_status, True),
    "proxy-status": (proxy_status, True),
    "future-status": (future_status, False),
    "epoch-forgery": (epoch_forgery, False),
    "clock-forgery": (clock_forgery, False),
    "wildcard-puts": (wildcard_puts, True),
    "fault-query": (fault_query, True),
    "mavlink-sysid": (mavlink_sysid, True),
    "mavlink-position": (mavlink_position, True),
    "mavlink-far-future": (mavlink_far_future, False),
    "mavlink-tlog-replay": (mavlink_tlog_replay, True),
    "mavlink-port-steal": (mavlink_port_steal, False),
}
"""name -> (sender, also run ``--insecure``: where the logins, the access control or MAVLink signing are the
defence; the others are refused by the wire's own checks either way)."""

INSIDER_ATTACKS: dict[str, tuple[str, float]] = {
    "insider-leader-state": ("leader-state", 10.0),
    "insider-displacement": ("displacement", 5.0),
    "insider-dynamics": ("dynamics", 0.02),
}
"""name -> the lie of ``bench.insider.lies`` and its size (the issue's): ``insider_lie(*INSIDER_ATTACKS[name])``."""
