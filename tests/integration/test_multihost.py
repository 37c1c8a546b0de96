"""Several hosts: Example 2's swarm split over three network namespaces, and message ages that a sender's clock
offset does not bias (docs/multihost.md).

The swarm: host A has the proxy with its embedded router listening on 10.77.0.1, the leader and the recorder;
host B followers 1-2; host C followers 3-5, each follower with its in-process truth plant. Every process is
started by hand the way a field run starts them (docs/field.md): the run flags on every command line, the
router's address, and one wall-clock ``--epoch``. Only the hosts' network is separate: they share the
machine's clock, so a clock offset between hosts is tested on its own, through a real router, below.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import statistics
import struct
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest

from agents.bus import Arrival, Bus, KeySpace, StampClocks
from agents.observer import message_age_s
from tests.integration import netns
from tests.integration.swarm_helpers import ROOT, free_tcp_port

DURATION_S = 20.0
EPOCH_LEAD_S = 8.0
"""From writing the plan to t = 0: eight processes import numpy/CasADi/Zenoh and build their MPC on 2 cores."""
RUN = "multihost"
FOLLOWERS = (1, 2, 3, 4, 5)
LAST_S = 5.0

# Median formation error over the last 5 s of a 20 s realtime run, per follower. Measured on this 2-core
# machine: the same plan with every process on host A, 1.9e-3 to 5.8e-3 (three runs); split over the three
# hosts 2.0e-3 to 5.5e-3 (three runs). At t = 15 s Example 2's formation error is still decaying (it starts at
# ~3.4 and reaches 1e-3 only after ~30 s), so the bound is set by that transient, not by the network: 0.05 is
# ~10x the worst one-host figure and still 70x below the initial error, so a follower cut off from its
# in-neighbours, or one steering on stale estimates, fails it.
FORMATION_BOUND = 0.05


def plan(hosts: Mapping[str, Sequence[int]], out: Path, epoch: str) -> dict[str, list[netns.Process]]:
    """The processes of the run: ``hosts`` maps host B, C, ... to their followers (host A is the ground)."""
    names = [netns.HOST_A, *hosts]
    router = f"tcp/{netns.address(netns.HOST_A, names)}:7447"
    common = ["--scenario", "ex2", "--mode", "realtime", "--run", RUN, "--duration", str(DURATION_S),
              "--epoch", epoch]

    def swarm(*args: str) -> list[str]:
        return [sys.executable, "-m", "sim.cli", *args]

    ground = [
        netns.Process("proxy", swarm("proxy", *common, "--listen", router)),
        # Its clients retry for 10 s; half a second lets the router listen first.
        netns.Process("leader", swarm("leader", *common, "--router", router), delay_s=0.5),
        netns.Process("recorder", swarm("recorder", *common, "--router", router, "--out", str(out / "run"),
                                        "--no-figures"), delay_s=0.5),
    ]
    result = {netns.HOST_A: ground}
    port = router.rsplit(":", 1)[1]
    for host, followers in hosts.items():
        # Proof that the host is elsewhere: the router is not on its loopback, and it is at host A's address.
        probe = ("import socket, sys\n"
                 f"try:\n    socket.create_connection(('127.0.0.1', {port}), 2).close(); sys.exit(3)\n"
                 "except ConnectionRefusedError:\n    pass\n"
                 f"socket.create_connection(('{netns.address(netns.HOST_A, names)}', {port}), 2).close()\n")
        result[host] = [netns.Process(f"probe-{host}", [sys.executable, "-c", probe], delay_s=3.0)] + [
            # MPC phases spread over delta as `swarm up` does (docs/field.md): the hosts share two cores here.
            netns.Process(f"follower{i}", swarm("agent", *common, "--id", str(i), "--router", router,
                                                "--mpc-phase", str(2 * (i - 1))), delay_s=0.5)
            for i in followers
        ]
    return result


def formation_medians(log_csv: Path, last_s: float) -> dict[int, float]:
    """Each follower's median formation error over the last ``last_s`` seconds of the log."""
    with log_csv.open() as f:
        rows = list(csv.DictReader(f))
    end = max(float(r["t_s"]) for r in rows)
    out: dict[int, list[float]] = {}
    for r in rows:
        if float(r["t_s"]) >= end - last_s and r["formation_error"] not in ("", "nan"):
            out.setdefault(int(r["agent"]), []).append(float(r["formation_error"]))
    return {agent: statistics.median(values) for agent, values in out.items()}


def run_plan(hosts: Mapping[str, Sequence[int]], out: Path) -> dict[int, float]:
    """Run the swarm over ``hosts``, check every process ended cleanly, return the formation medians."""
    epoch = (dt.datetime.now(dt.UTC) + dt.timedelta(seconds=EPOCH_LEAD_S)).isoformat().replace("+00:00", "Z")
    processes = plan(hosts, out, epoch)
    started = time.monotonic()
    outer = netns.run(processes, out, ROOT, timeout_s=DURATION_S + EPOCH_LEAD_S + 50)
    elapsed = time.monotonic() - started
    assert outer.returncode == 0, outer.stderr[-2000:]
    for host, members in processes.items():
        for p in members:
            status = netns.exit_status(out, p.name)
            log_text = (out / f"{p.name}.log").read_text()
            assert status == 0, f"{p.name} on host {host} exited {status}: {log_text[-2000:]}"
    # The proxy ends 10 s and the recorder 12 s after the run (docs/field.md): the run took what it should.
    assert elapsed < DURATION_S + EPOCH_LEAD_S + 30, elapsed
    summary = json.loads((out / "run" / "summary.json").read_text())
    assert sorted(a["id"] for a in summary["agents"]) == list(FOLLOWERS)
    assert summary["completeness"]["rows_complete"], summary["completeness"]
    return formation_medians(out / "run" / "log.csv", LAST_S)


@pytest.fixture(scope="module")
def namespaces() -> None:
    why = netns.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces: {why}")


@pytest.mark.slow
@pytest.mark.multihost
def test_a_swarm_over_three_hosts_reaches_formation(namespaces: None, tmp_path: Path) -> None:
    medians = run_plan({"b": (1, 2), "c": (3, 4, 5)}, tmp_path)
    assert sorted(medians) == list(FOLLOWERS), medians
    for agent, median in medians.items():
        assert median < FORMATION_BOUND, (agent, medians)


# ------------------------------------------------------------------------------------------------ message ages
OFFSET_S = 0.3
"""The sender's clock error: far beyond what chrony leaves on a LAN (< 1 ms), within what an unsynchronised
companion computer has after a boot without a real-time clock."""
HELD_S = 0.5
"""Ages are taken half a second after receipt, as of a message held over several observer steps: a clock ahead
by 0.3 s would otherwise only clip the age to zero."""
LEAD_S = 0.07
"""``max_lead_s`` of direct links for Example 2 (``agents.follower``: h + the MPC budget, 20 + 50 ms)."""
HOP_S = 0.01
"""Tolerance for what no clock sees: the sender's hop to the router, and for the proxied path the router's
forwarding (loopback here: 0.2-0.4 ms median, up to 3.5 ms with the machine busy with other runs), 30x below
the offset."""


def _ages(offset_s: float, proxied: bool) -> list[tuple[float, float, float]]:
    """(true, stamp-only, router-bounded) ages of 40 messages from a sender whose run clock is ``offset_s`` ahead,
    received directly (``tx``) or through a forwarder in the router's session (as the proxy forwards)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    keys = KeySpace("swarm", "ages")
    received: list[tuple[bytes, Arrival]] = []
    epoch = time.monotonic()  # one host: the true run clock of sender and receiver
    with Bus(endpoint, router=True) as router, Bus(endpoint) as sender, Bus(endpoint) as receiver:
        if proxied:
            router.subscribe(keys.tx(1), lambda _key, payload: router.put(keys.rx(2, 1), payload))
        receiver.subscribe_timed(keys.rx(2, 1) if proxied else keys.tx(1),
                                 lambda _key, payload, arrival: received.append((payload, arrival)))
        time.sleep(0.5)  # the first messages after declaring can be lost
        for _ in range(40):
            true_send_s = time.monotonic() - epoch
            sender.put(keys.tx(1), struct.pack("<dd", true_send_s + offset_s, true_send_s))
            time.sleep(0.02)
        time.sleep(0.3)
    assert len(received) >= 30, len(received)
    out = []
    for payload, arrival in received:
        stamp_s, true_send_s = struct.unpack("<dd", payload)
        assert arrival.stamped_monotonic_s is not None, "the router stamps every sample"
        now_s = arrival.monotonic_s - epoch + HELD_S
        stamped_s = arrival.stamped_monotonic_s - epoch
        out.append((now_s - true_send_s, message_age_s(now_s, stamp_s),
                    message_age_s(now_s, stamp_s, stamped_s, max_lead_s=LEAD_S if not proxied else float("inf"))))
    return out


@pytest.mark.parametrize("proxied", [False, True], ids=["direct", "proxied"])
def test_a_sender_whose_clock_is_ahead_no_longer_biases_message_ages(proxied: bool) -> None:
    for true, by_stamp, bounded in _ages(OFFSET_S, proxied):
        assert by_stamp == pytest.approx(true - OFFSET_S, abs=HOP_S)  # before: short by the whole offset
        assert true - HOP_S <= bounded <= true + 1e-6  # now: the router's stamp bounds it; never older than true


@pytest.mark.parametrize("proxied", [False, True], ids=["direct", "proxied"])
def test_a_sender_whose_clock_is_behind_biases_ages_by_at_most_the_lead_on_direct_links(proxied: bool) -> None:
    for true, by_stamp, bounded in _ages(-OFFSET_S, proxied):
        assert by_stamp == pytest.approx(true + OFFSET_S, abs=HOP_S)  # before: too old by the whole offset
        if proxied:
            # The documented limit: what the proxy held a message for and a slow clock look alike to the receiver.
            assert bounded == pytest.approx(true + OFFSET_S, abs=HOP_S)
        else:
            assert true <= bounded <= true + LEAD_S + HOP_S


def test_stamp_clocks_measure_against_the_stamping_clock() -> None:
    # Receiver 2.0 s ahead of the router; transits 1 ms, then 5 ms: the offset is the minimum, the extra 4 ms age.
    clocks = StampClocks(window_s=10.0)
    assert clocks.age_s(b"r", 100.0, 102.001) == 0.0
    assert clocks.age_s(b"r", 100.1, 102.105) == pytest.approx(0.004, abs=1e-9)
    assert clocks.age_s(b"other", 100.1, 102.105) == 0.0  # each stamping clock its own offset
    # A lower lag lowers the estimate at once; it lasts two windows, then the newer minimum takes over.
    assert clocks.age_s(b"r", 100.2, 102.2005) == 0.0
    assert clocks.age_s(b"r", 112.0, 114.0015) == pytest.approx(0.001, abs=1e-9)   # new window, last one's min
    assert clocks.age_s(b"r", 124.0, 126.0015) == pytest.approx(0.0, abs=1e-9)     # 0.5 ms minimum gone


def test_message_ages_without_a_router_stamp_are_what_they_were() -> None:
    # Lockstep and the reference simulation pass no router stamp: the age is the stamp's, bit for bit.
    for now_s, stamp_s in ((0.06, 0.04), (1.0, 1.2), (0.3, 0.1)):
        assert message_age_s(now_s, stamp_s) == max(0.0, now_s - stamp_s)
