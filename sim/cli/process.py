"""The helpers that build and rewrite the launcher's children's argv (``sim.cli.plan`` builds their specs with
them; ``sim.cli.supervisor`` runs them as ``Child``)."""

from __future__ import annotations

import datetime as dt
import re
import socket
from pathlib import Path

from agents.errors import SwarmError
from agents.runtime import EPOCH_FROM_LAUNCHER


def ready_timeout_s(followers: int) -> float:
    """How long a realtime swarm may take to become ready (imports, MPC builds, vehicle handshakes; 2 cores)."""
    return 60.0 + 2.0 * followers


T0_LINE = "t = 0 at "
"""What precedes the wall-clock time of the realtime t = 0 (ISO 8601, UTC, ``Z``) in ``swarm up``'s output."""


def t0_from_output(text: str) -> float:
    """The Unix time of t = 0 from what ``swarm up`` printed (its ``t = 0 at 2026-12-13T22:08:59.359Z``)."""
    found = re.search(re.escape(T0_LINE) + r"(\S+)Z", text)
    if not found:
        raise ValueError(f"no '{T0_LINE}...Z' line: a realtime `swarm up` prints one once every process is ready")
    return dt.datetime.fromisoformat(found.group(1)).replace(tzinfo=dt.UTC).timestamp()


def with_epoch(argv: list[str], epoch: float) -> list[str]:
    """argv with ``--epoch launcher`` replaced by the fixed epoch (what a restarted child is given)."""
    out = list(argv)
    for k in range(len(out) - 1):
        if out[k] == "--epoch" and out[k + 1] == EPOCH_FROM_LAUNCHER:
            out[k + 1] = repr(epoch)
    return out


PX4_SITL_API_PORT = 14540
"""PX4 SITL instance i sends its offboard/API link to UDP 14540 + i: the default URL of external vehicle i."""


def external_vehicle_url(url: str | None, agent_id: int) -> str:
    """Follower i's vehicle in ``--vehicles external``: the scenario's ``vehicle_url``, else PX4 SITL's convention."""
    return url or f"udpin:0.0.0.0:{PX4_SITL_API_PORT + agent_id}"


def safe_output_dir(given: str | None, default: Path) -> Path:
    """The results directory: as given (the user's choice), or the default, which must stay under runs/.

    The default is built from the scenario's name, which a scenario file sets: ``name = "../../.."`` must not
    write outside runs/.
    """
    if given:
        return Path(given)
    runs = Path("runs").resolve()
    if runs not in default.resolve().parents:
        raise SwarmError(f"scenario name gives results directory {default}, outside runs/: rename the scenario "
                         f"or give --out")
    return default


def mpc_phase(agent_id: int, ticks_per_mpc: int) -> int:
    """The realtime MPC phase (in ticks within delta) `swarm up` gives follower ``agent_id``: round robin."""
    return (agent_id - 1) % ticks_per_mpc


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port nothing listens on right now (loopback)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


