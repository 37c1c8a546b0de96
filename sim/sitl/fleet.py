"""Start N real autopilot SITL instances from a build the user names, on the field template's ports; stop them.

No autopilot source or binary is part of this project: the user builds PX4 (``make px4_sitl_default``) or
ArduCopter (``./waf configure --board sitl && ./waf copter``) and names the build with ``--build`` or an
environment variable (``PX4_SITL_BUILD``, ``ARDUPILOT_SITL_BUILD``). Instance i is the vehicle of follower i of
``deploy/scenarios/field.toml`` (and ``field_one.toml``, ``field_ardupilot.toml``):

- **PX4 SIH** (airframe 10040 ``sihsim_quadx``: the simulator runs inside the PX4 process, no Gazebo): instance
  i sends its offboard/API link to UDP 14540 + i (the follower's ``udpin:0.0.0.0:14540+i``, system id i + 1) and
  its GCS link to 14550. Parameters are set at run time with ``px4-param --instance i set``.
- **ArduCopter** (``--model quad``, stock ``copter.parm``): SERIAL1 is a UDP client to 14540 + i (the same
  follower URL), SERIAL0 a UDP client to 14550 (a ground station). Over TCP SITL serves one client per port,
  which is why the fleet uses UDP. Its position (LOCAL_POSITION_NED) exists only once the EKF uses GPS, ~41 s
  after boot: the followers' ``--start-timeout`` must cover it. Parameters go into a defaults file read at boot.

Each instance runs in a fresh private working directory (0700), its console in ``console.log`` there; the
directories are removed at the end unless kept. Every instance gets SIGKILL from the kernel if the process that
started it dies (PR_SET_PDEATHSIG), so none outlives it.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from agents import kinds

log = logging.getLogger("swarm.sitl")

API_BASE_PORT = 14540
"""Instance i's offboard/API link is UDP 14540 + i (PX4's multi-instance convention; ArduCopter follows it here)."""
GCS_PORT = 14550
"""Where every instance sends its ground-station link."""
STOP_GRACE_S = 5.0
"""SIGTERM, then SIGKILL after this long."""


class SitlError(RuntimeError):
    """A SITL build that cannot be used, or an instance that did not start."""


def die_with_parent() -> None:
    """``preexec_fn``: the child gets SIGKILL if its parent dies, even by SIGKILL (Linux; no orphans)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class Autopilot:
    """How to start one kind of SITL instance."""

    name: kinds.Autopilot
    build_env: str
    """The environment variable that names the build when ``--build`` is not given."""
    find_binary: Callable[[Path], Path]
    """The executable from the build the user named (raises SitlError with what was looked for)."""
    ready_marker: str | None
    """What the console prints once the instance can be flown; None: only that the process stays up."""


def _first_existing(build: Path, candidates: Sequence[str], what: str) -> Path:
    for relative in candidates:
        path = build / relative
        if path.is_file() and os.access(path, os.X_OK):
            return path
    looked = ", ".join(str(build / c) for c in candidates)
    raise SitlError(f"no {what} in {build} (looked for {looked}): build it first")


def _px4_binary(build: Path) -> Path:
    # The build directory itself (build/px4_sitl_default) or the source tree that contains it.
    return _first_existing(build, ("bin/px4", "build/px4_sitl_default/bin/px4"), "PX4 SITL binary")


def _arducopter_binary(build: Path) -> Path:
    return _first_existing(build, ("build/sitl/bin/arducopter", "bin/arducopter", "arducopter"),
                           "ArduCopter SITL binary")


PX4 = Autopilot(kinds.Autopilot.PX4, "PX4_SITL_BUILD", _px4_binary, "Ready for takeoff")
ARDUPILOT = Autopilot(kinds.Autopilot.ARDUPILOT, "ARDUPILOT_SITL_BUILD", _arducopter_binary, None)
AUTOPILOTS: dict[kinds.Autopilot, Autopilot] = {a.name: a for a in (PX4, ARDUPILOT)}
"""The SITL kinds by name (``swarm sitl px4|ardupilot``)."""


def resolve_build(autopilot: Autopilot, given: str | Path | None) -> Path:
    """The build directory: ``given``, else the autopilot's environment variable; SitlError if neither."""
    value = given if given is not None else os.environ.get(autopilot.build_env)
    if not value:
        raise SitlError(f"no {autopilot.name} build: give --build PATH or set {autopilot.build_env}")
    build = Path(value).expanduser().resolve()
    if not build.is_dir():
        raise SitlError(f"{autopilot.name} build {build} is not a directory")
    autopilot.find_binary(build)  # fails now, with what was looked for, rather than at the first start
    return build


def parse_params(items: Sequence[str]) -> list[tuple[str, float]]:
    """``NAME=VALUE`` items as (name, value); ValueError naming the bad item."""
    out: list[tuple[str, float]] = []
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not name.replace("_", "").isalnum():
            raise ValueError(f"--param {item!r}: expected NAME=VALUE (e.g. SIH_KDV=0)")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"--param {item!r}: VALUE must be a number") from None
        if number != number or number in (float("inf"), float("-inf")):
            raise ValueError(f"--param {item!r}: VALUE must be finite")
        out.append((name.strip().upper(), number))
    return out


@dataclass
class Instance:
    """One running SITL instance."""

    number: int
    workdir: Path
    process: subprocess.Popen[bytes]
    started_s: float
    ready_s: float | None = None
    exit_logged: bool = False

    @property
    def console(self) -> Path:
        """The instance's console output."""
        return self.workdir / "console.log"

    @property
    def api_port(self) -> int:
        """The UDP port its offboard/API link sends to (the follower's ``udpin`` port)."""
        return API_BASE_PORT + self.number


@dataclass
class SitlFleet:
    """N instances of one autopilot, numbered ``first .. first + count - 1`` (instance i flies follower i).

    Use as a context manager, or ``start()`` / ``stop()``; ``stop()`` is idempotent.
    """

    autopilot: Autopilot
    build: Path
    count: int
    first: int = 1
    params: list[tuple[str, float]] = field(default_factory=list)
    workroot: Path | None = None
    keep: bool = False
    speedup: float = 1.0
    instances: list[Instance] = field(default_factory=list)
    _own_root: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.count <= 32:
            raise ValueError(f"count must lie in 1..32, got {self.count}")
        if not 0 <= self.first <= 200:
            raise ValueError(f"first instance must lie in 0..200, got {self.first}")
        if self.autopilot is PX4 and self.speedup != 1.0:
            raise ValueError("PX4 SIH runs in real time only here (speedup 1)")

    # ------------------------------------------------------------------------------------------------ run
    def start(self, ready_timeout_s: float = 60.0) -> None:
        """Start every instance and wait until each is ready (PX4: "Ready for takeoff"); SitlError otherwise."""
        if self.workroot is None:
            self.workroot, self._own_root = Path(tempfile.mkdtemp(prefix=f"swarm-sitl-{self.autopilot.name}-")), True
        try:
            self.workroot.mkdir(mode=0o700, parents=True, exist_ok=True)
            os.chmod(self.workroot, 0o700)  # consoles and parameters: private to the user who runs them
        except OSError as exc:
            raise SitlError(f"working directory {self.workroot}: {exc.strerror}") from None
        binary = self.autopilot.find_binary(self.build)
        try:
            for number in range(self.first, self.first + self.count):
                self.instances.append(self._launch(binary, number))
            self._wait_ready(time.monotonic() + ready_timeout_s)
            if self.autopilot is PX4:
                for instance in self.instances:
                    self._set_px4_params(instance)
        except BaseException:
            self.stop()
            raise

    def _launch(self, binary: Path, number: int) -> Instance:
        workdir = self.workroot / f"instance-{number}"  # type: ignore[operator]
        if workdir.exists():
            shutil.rmtree(workdir)
        workdir.mkdir(mode=0o700)
        env = dict(os.environ)
        if self.autopilot is PX4:
            self._clear_stale_px4_socket(number)
            env.update(PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
            argv = [str(binary), "-i", str(number), "-d", str(binary.parent.parent / "etc")]
        else:
            argv = self._arducopter_argv(binary, number, workdir)
        with (workdir / "console.log").open("wb") as console:
            process = subprocess.Popen(argv, cwd=workdir, env=env, stdin=subprocess.DEVNULL, stdout=console,
                                       stderr=subprocess.STDOUT, preexec_fn=die_with_parent)
        log.info("%s instance %d started (pid %d): API link to UDP %d, console %s", self.autopilot.name, number,
                 process.pid, API_BASE_PORT + number, workdir / "console.log")
        return Instance(number, workdir, process, time.monotonic())

    def _arducopter_argv(self, binary: Path, number: int, workdir: Path) -> list[str]:
        source = self._ardupilot_source(binary)
        defaults = [source / "Tools/autotest/default_params/copter.parm"]
        extra = workdir / "fleet.parm"
        # System id i + 1 as PX4 instance i has, so one ground station on 14550 tells the vehicles apart
        # (MAV_SYSID since ArduPilot 4.7, SYSID_THISMAV before: the name a build does not know is ignored).
        lines = [f"MAV_SYSID {number + 1}", f"SYSID_THISMAV {number + 1}",
                 *(f"{name} {value:g}" for name, value in self.params)]
        extra.write_text("\n".join(lines) + "\n")
        defaults.append(extra)
        argv = [str(binary), "--model", "quad", "--defaults", ",".join(str(d) for d in defaults),
                "-I", str(number), "-w", "--serial0", f"udpclient:127.0.0.1:{GCS_PORT}",
                "--serial1", f"udpclient:127.0.0.1:{API_BASE_PORT + number}"]
        if self.speedup != 1.0:
            argv += ["--speedup", f"{self.speedup:g}"]
        return argv

    def _ardupilot_source(self, binary: Path) -> Path:
        for candidate in (self.build, *binary.parents):
            if (candidate / "Tools/autotest/default_params/copter.parm").is_file():
                return candidate
        raise SitlError(f"no Tools/autotest/default_params/copter.parm above {binary}: name the ArduPilot source "
                        "tree (the directory that holds build/sitl/bin/arducopter) as the build")

    def _wait_ready(self, deadline: float) -> None:
        marker = self.autopilot.ready_marker
        pending = list(self.instances)
        while pending:
            for instance in list(pending):
                if instance.process.poll() is not None:
                    tail = _tail(instance.console)
                    raise SitlError(f"{self.autopilot.name} instance {instance.number} exited with "
                                    f"{instance.process.returncode} while starting; its console ends:\n{tail}")
                up_s = time.monotonic() - instance.started_s
                if (marker is None and up_s >= 1.0) or (marker is not None and marker in _read(instance.console)):
                    instance.ready_s = up_s
                    log.info("%s instance %d ready after %.1f s", self.autopilot.name, instance.number, up_s)
                    pending.remove(instance)
            if pending and time.monotonic() > deadline:
                numbers = ", ".join(str(i.number) for i in pending)
                raise SitlError(f"{self.autopilot.name} instance(s) {numbers} not ready in time "
                                f"(no {marker!r} on the console)")
            if pending:
                time.sleep(0.2)

    def _set_px4_params(self, instance: Instance) -> None:
        tool = self.autopilot.find_binary(self.build).parent / "px4-param"
        for name, value in self.params:
            text = f"{value:g}"
            done = subprocess.run([str(tool), "--instance", str(instance.number), "set", name, text],
                                  cwd=instance.workdir, capture_output=True, timeout=10.0, check=False)
            if done.returncode != 0:
                raise SitlError(f"px4 instance {instance.number}: px4-param set {name} {text} failed: "
                                f"{done.stdout.decode(errors='replace').strip()[-300:]}")
            log.info("px4 instance %d: %s = %s", instance.number, name, text)

    @staticmethod
    def _clear_stale_px4_socket(number: int) -> None:
        # PX4's command server socket; a dead instance of ours leaves it and the next start would refuse.
        path = Path(f"/tmp/px4-sock-{number}")
        if not path.exists():
            return
        if path.stat().st_uid != os.getuid():
            raise SitlError(f"{path} belongs to another user: PX4 instance {number} is theirs; pick --first")
        if _socket_in_use(path):
            raise SitlError(f"PX4 instance {number} is already running ({path} answers): stop it or pick --first")
        path.unlink()

    def dead(self) -> list[Instance]:
        """Instances that have exited (each reported once in the log)."""
        gone = [i for i in self.instances if i.process.poll() is not None]
        for instance in gone:
            if not instance.exit_logged:
                instance.exit_logged = True
                log.error("%s instance %d exited with %s; its console ends:\n%s", self.autopilot.name,
                          instance.number, instance.process.returncode, _tail(instance.console))
        return gone

    def stop(self) -> None:
        """SIGTERM every instance, SIGKILL what is left after ``STOP_GRACE_S``; remove their directories and
        PX4's command sockets (unless ``keep``: then the directories stay for their consoles and logs)."""
        for instance in self.instances:
            if instance.process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    instance.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for instance in self.instances:
            try:
                instance.process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                instance.process.kill()
                instance.process.wait()
            if self.autopilot is PX4:
                with contextlib.suppress(OSError, SitlError):
                    self._clear_stale_px4_socket(instance.number)
        if self.instances:
            log.info("%s: %d instance(s) stopped", self.autopilot.name, len(self.instances))
        if self.workroot is not None and not self.keep:
            for instance in self.instances:
                shutil.rmtree(instance.workdir, ignore_errors=True)
            if self._own_root:
                shutil.rmtree(self.workroot, ignore_errors=True)
        self.instances = []

    def __enter__(self) -> SitlFleet:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def _socket_in_use(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.5)
        try:
            probe.connect(str(path))
        except OSError:
            return False
        return True


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def _tail(path: Path, lines: int = 15) -> str:
    return "\n".join(_read(path).splitlines()[-lines:])


__all__ = ["ARDUPILOT", "AUTOPILOTS", "PX4", "Autopilot", "Instance", "SitlError", "SitlFleet", "parse_params",
           "resolve_build"]
