"""The launcher's processes: a supervised child, and the helpers that build and rewrite the children's argv.

``sim.cli.plan`` builds the children's specs with these helpers, ``sim.cli.supervisor`` runs them as ``Child``.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import socket
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from agents.bus import CONFIG_ENV, role_environment
from agents.errors import SwarmError
from agents.runtime import EPOCH_FROM_LAUNCHER
from sim.sitl.fleet import die_with_parent

if TYPE_CHECKING:
    from sim.cli.plan import ChildSpec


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


@dataclass
class Child:
    """One supervised process of the plan: its spec, its current process and its history."""

    spec: ChildSpec
    process: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    next_start: float = 0.0
    """Monotonic time of its next (re)start, once it has died and is to be restarted."""
    finished: bool = False
    """It ended the run normally (exit 0)."""
    gave_up: str | None = None
    """Why the launcher gave up on it (it is never started again), or None."""
    exit_codes: list[int] = field(default_factory=list)
    epoch: float | None = None
    """The run's epoch once fixed (realtime): what replaces ``--epoch launcher`` from then on."""

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def log_path(self) -> Path:
        return self.spec.log_path

    @property
    def argv(self) -> list[str]:
        """Its command line now: a process (re)started after the epoch was fixed is given it."""
        argv = list(self.spec.argv)
        return argv if self.epoch is None else with_epoch(argv, self.epoch)

    def environment(self) -> dict[str, str]:
        """The launcher's environment with its Zenoh identity and the plan's additions."""
        spec = self.spec
        env = role_environment(spec.zenoh_roles) if spec.zenoh_roles else dict(os.environ)
        if spec.zenoh_config is not None:
            env[CONFIG_ENV] = str(spec.zenoh_config)
        elif not spec.zenoh_roles:
            env.pop(CONFIG_ENV, None)  # no Zenoh: no credentials either (the launcher's own are not its)
        env.update(spec.environment)
        return env

    def start(self) -> None:
        """Start it (again), its output appended to its log."""
        self.log_path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        descriptor = os.open(self.log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        os.fchmod(descriptor, 0o600)  # a log names the run's keys and ports: its user's only
        with os.fdopen(descriptor, "ab") as handle:
            self.process = subprocess.Popen(self.argv, stdout=handle, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, preexec_fn=die_with_parent,
                                            env=self.environment())

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None and self.process.poll() is None else None

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None
