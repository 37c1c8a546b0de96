"""`swarm up`'s supervisor: runs a plan's children, restarts what dies, gives up, and stops them all.

The restart policy (``RestartPolicy.on_exit``, pure) decides what an exit means, by the child's role:

- exit 0 of a participant (leader, follower): it finished the run; of the proxy after the run's end in
  realtime: it ended by itself.
- the proxy is essential: its death ends the run, except in realtime with the embedded router once the epoch
  is fixed, where it is restarted like the others (its clients reconnect by themselves; the outage is
  recorded). In lockstep it is also the clock, whose state (who acknowledged which tick) dies with it.
- a follower that exits with ``VEHICLE_REFUSED_EXIT_CODE`` (its vehicle refused it: a restart would be refused
  again, and 8 of them starved the machine of CPU) is given up on at once, and the rest of the run goes on;
  its results are then incomplete (``summary.json: completeness``).
- a recorder that exits with ``STORAGE_EXIT_CODE`` (its results directory is full, read-only or failing: it
  stopped recording on purpose, keeping what it had written) is given up on at once and the swarm flies on:
  the vehicles are not the recorder's, and a restart would only fail again. The launcher repeats its one line.
- any other exit is restarted after 0.5, 1, 2, 4, 8, 8, ... s, up to ``max_restarts`` (8) restarts; a child
  that keeps dying is broken, not unlucky: it is given up on and the run ends.

``Supervisor`` applies it to running ``Child`` processes, records the router's outages, and stops everything in
dependency order (``stop_all``).
"""

from __future__ import annotations

import enum
import logging
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from agents.bus import CONFIG_ENV, role_environment
from agents.kinds import Mode
from sim.cli.common import RECORDING_STOPPED, STORAGE_EXIT_CODE, VEHICLE_REFUSED_EXIT_CODE
from sim.cli.plan import ChildSpec, Plan, Role
from sim.cli.process import with_epoch
from sim.sitl.fleet import die_with_parent

log = logging.getLogger("swarm.up")

MAX_RESTARTS = 8
FINISH_GRACE_S = {Mode.REALTIME: 60.0, Mode.LOCKSTEP: 600.0}
"""How long after the epoch + duration the participants may take to finish (lockstep runs at its own pace)."""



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


def last_line_with(path: Path, text: str, tail_bytes: int = 8192) -> str | None:
    """The last line of the log at ``path`` that contains ``text``, from ``text`` on (None if none)."""
    try:
        with path.open("rb") as handle:
            handle.seek(max(0, path.stat().st_size - tail_bytes))
            lines = handle.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    found = [line[line.index(text):] for line in lines if text in line]
    return found[-1] if found else None


class Action(enum.Enum):
    """What the supervisor does about a child that exited."""

    FINISHED = "finished"
    RESTART = "restart"
    GIVE_UP = "give up"
    """Never start it again; the run goes on."""
    END_RUN = "end run"
    """Stop the whole run (a failure)."""


@dataclass(frozen=True)
class Verdict:
    """The policy's answer to one exit."""

    action: Action
    reason: str = ""
    delay_s: float = 0.0
    """RESTART: after this long."""
    gave_up: bool = False
    """END_RUN: because the child was given up on (it counts against the results' completeness)."""


@dataclass(frozen=True)
class ExitContext:
    """What the policy needs to know of the run when a child exits."""

    mode: Mode
    external_router: bool
    epoch_fixed: bool
    """Realtime: the epoch is fixed (always True in lockstep)."""
    run_over: bool
    """The run's duration has passed since the epoch."""


@dataclass(frozen=True)
class RestartPolicy:
    """Restarts with exponential backoff, and when to give up (module docstring)."""

    max_restarts: int = MAX_RESTARTS
    first_delay_s: float = 0.5
    max_delay_s: float = 8.0

    def delay_s(self, restart: int) -> float:
        """The wait before restart number ``restart`` (1, 2, ...)."""
        return min(self.max_delay_s, self.first_delay_s * 2 ** (restart - 1))

    def router_restarts(self, role: Role, run: ExitContext) -> bool:
        """The proxy, embedded router and not the clock, once the run has begun: restarted like the others."""
        return role is Role.PROXY and run.mode == Mode.REALTIME and run.epoch_fixed and not run.external_router

    def on_exit(self, role: Role, code: int, restarts: int, run: ExitContext) -> Verdict:
        """What to do about a child of ``role`` that exited with ``code`` after ``restarts`` restarts."""
        if code == 0 and role.participant:
            return Verdict(Action.FINISHED, "the run ended for it")
        if code == 0 and role is Role.PROXY and run.run_over:
            return Verdict(Action.FINISHED, "a realtime proxy ends by itself after the run: not an outage")
        if role is Role.PROXY and not self.router_restarts(role, run):
            return Verdict(Action.END_RUN, f"exited with code {code}")
        if role is Role.FOLLOWER and code == VEHICLE_REFUSED_EXIT_CODE:
            return Verdict(Action.GIVE_UP, f"its vehicle refused it (exit code {code}): not restarted")
        if role is Role.RECORDER and code == STORAGE_EXIT_CODE:
            return Verdict(Action.GIVE_UP, f"its results directory refused a write (disk full or read-only; exit "
                                           f"code {code}): recording stopped, not restarted")
        if restarts >= self.max_restarts:
            return Verdict(Action.END_RUN, f"died {restarts + 1} times", gave_up=True)
        return Verdict(Action.RESTART, f"exited with code {code}", delay_s=self.delay_s(restarts + 1))


class RouterOutages:
    """Run times [from, to] the embedded router was down (realtime), which explain the rows lost meanwhile."""

    def __init__(self) -> None:
        self.spans: list[list[float]] = []

    @property
    def open(self) -> bool:
        return bool(self.spans) and math.isinf(self.spans[-1][1])

    def begin(self, run_t: float) -> None:
        # What was published until every follower is heard again is lost (1 s: in flight before).
        self.spans.append([run_t - 1.0, math.inf])

    @property
    def began(self) -> float:
        """The run time the open outage began (the death)."""
        return self.spans[-1][0] + 1.0

    def end(self, run_t: float) -> None:
        self.spans[-1][1] = run_t

    def closed(self, duration_s: float) -> list[tuple[float, float]]:
        """Every outage, one still open at the end ending with the run."""
        return [(a, b if math.isfinite(b) else duration_s) for a, b in self.spans]


class Supervisor:
    """Runs a plan's children under ``RestartPolicy`` (module docstring)."""

    def __init__(self, plan: Plan, policy: RestartPolicy | None = None, *,
                 on_start: Callable[[Child], None] | None = None,
                 heard_from_all_since: Callable[[float], bool] | None = None) -> None:
        """``on_start``: called before a child is restarted; ``heard_from_all_since(run_t)``: whether every
        follower has reported since run time ``run_t`` (what ends a router outage)."""
        self.plan = plan
        self.policy = policy or RestartPolicy()
        self.children = {spec.name: Child(spec) for spec in plan.children}
        self.epoch = plan.epoch
        self.outages = RouterOutages()
        self._on_start = on_start or (lambda _child: None)
        self._heard = heard_from_all_since or (lambda _t: True)

    # ------------------------------------------------------------------------------------------- state
    @property
    def participants(self) -> list[Child]:
        return [c for c in self.children.values() if c.spec.role.participant]

    @property
    def gave_up(self) -> list[str]:
        return [name for name, c in self.children.items() if c.gave_up is not None]

    def fix_epoch(self, epoch: float) -> None:
        """The epoch is fixed: every child (re)started from now on is given it on its command line."""
        self.epoch = epoch
        for child in self.children.values():
            child.epoch = epoch

    def processes(self) -> dict[str, dict[str, object]]:
        """Per child what ``summary.json: completeness`` records: restarts, exit codes, given up on (why)."""
        return {name: {"restarts": c.restarts, "exit_codes": list(c.exit_codes), "gave_up": c.gave_up is not None,
                       **({"gave_up_reason": c.gave_up} if c.gave_up else {})} for name, c in self.children.items()}

    # ------------------------------------------------------------------------------------------ running
    def start(self, *names: str) -> None:
        """First start of the children called ``names``."""
        for name in names:
            self.children[name].start()

    def poll(self, now: float) -> tuple[int, str] | None:
        """One pass: start what is due, apply the policy to what exited; ``(exit code, reason)`` to end the run."""
        c = self.plan.config
        run = ExitContext(c.mode, bool(c.external_router), self.epoch is not None,
                          self.epoch is not None and now > self.epoch + c.duration_s)
        for name, child in self.children.items():
            if child.finished or child.gave_up is not None or child.running():
                continue
            if child.process is None:
                if child.restarts and now >= child.next_start:
                    self._on_start(child)
                    child.start()
                continue
            code = child.process.returncode
            child.exit_codes.append(code)
            verdict = self.policy.on_exit(child.spec.role, code, child.restarts, run)
            if verdict.action is Action.FINISHED:
                child.finished = True
            elif verdict.action is Action.GIVE_UP:
                said = last_line_with(child.log_path, RECORDING_STOPPED) if code == STORAGE_EXIT_CODE else None
                child.gave_up = said or verdict.reason  # the recorder's own line: when, why, what it kept
                child.process = None
                print(f"swarm up: {name}: {child.gave_up}; given up on, the run goes on without it "
                      f"(see {child.log_path})", flush=True)
            elif verdict.action is Action.END_RUN:
                if verdict.gave_up:
                    child.gave_up = verdict.reason
                return 1, f"{name} {verdict.reason} (see {child.log_path})"
            else:
                self._schedule_restart(child, code, verdict, now)
        # The router is back: the outage ends once every follower has been heard from since it began.
        if (self.outages.open and self.children["proxy"].running() and self.epoch is not None
                and self._heard(self.outages.began)):
            self.outages.end(now - self.epoch)
        if all(p.finished or p.gave_up is not None for p in self.participants):
            return 0, "end of run"
        if self.epoch is not None and now > self.epoch + c.duration_s + FINISH_GRACE_S[c.mode]:
            return 1, "the run did not finish in time"
        return None

    def _schedule_restart(self, child: Child, code: int, verdict: Verdict, now: float) -> None:
        if child.spec.role is Role.PROXY and self.epoch is not None:
            self.outages.begin(now - self.epoch)
        child.restarts += 1
        child.process = None
        child.next_start = now + verdict.delay_s
        log.warning("%s exited with code %s: restart %d in %.1f s", child.name, code, child.restarts,
                    verdict.delay_s)
        print(f"swarm up: {child.name} exited with code {code}; restart {child.restarts} in {verdict.delay_s:.1f} s",
              flush=True)

    # ----------------------------------------------------------------------------------------- stopping
    def ensure_recorder(self, alive_since: Callable[[], float | None], timeout_s: float) -> bool:
        """End of run: a recorder that died, or is still starting after a restart, must be up to write the
        results (SIGTERM during its set-up would stop it with nothing written). Starts it if it is down."""
        child = self.children.get("recorder")
        if child is None or child.gave_up is not None:
            return False  # given up on (its disk is full): starting it again would only fail again
        fresh_after = -math.inf
        if not child.running():
            fresh_after = time.monotonic()
            if child.process is not None:
                child.exit_codes.append(child.process.returncode)
            child.restarts += 1
            self._on_start(child)
            log.warning("the recorder is down at the end of the run: starting it to write the results")
            child.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and child.running():
            since = alive_since()
            # A token older than this start is the dead predecessor's, not yet seen to go.
            if since is not None and since > fresh_after:
                return True
            time.sleep(0.05)
        return False

    def stop_all(self, end_of_run: bool, recorder_alive_since: Callable[[], float | None]) -> None:
        """SIGTERM in dependency order (participants; the recorder and the vehicles, which need nothing from
        each other; the proxy, the router of all of them), then SIGKILL.

        Interrupted (Ctrl-C, SIGTERM, a failure): everything is down within 5 s, each child with its share of
        the time. At the normal end of a run the recorder may take longer: it is writing the results, and one
        that died, or is restarting, is (re)started and waited for first (``ensure_recorder``).
        """
        plan = self.plan
        groups: list[dict[str, float]] = [
            {n: 1.5 for n in plan.names(Role.LEADER, Role.FOLLOWER)},
            # Vehicles first: waited for (briefly) while the recorder writes the results.
            {**{n: 0.6 for n in plan.names(Role.VEHICLE)}, "recorder": 60.0 if end_of_run else 1.8},
            {"proxy": 0.6},
        ]
        for k, group in enumerate(groups):
            if (k == 1 and end_of_run and "recorder" not in self.gave_up
                    and not self.ensure_recorder(recorder_alive_since, 60.0)):
                log.error("the recorder did not come up to write the results (see %s)",
                          self.plan.config.out / "logs")
            started = time.monotonic()
            running = [self.children[n] for n in group if n in self.children and self.children[n].running()]
            for child in running:
                child.process.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
            for child in running:
                try:
                    child.process.wait(timeout=max(0.05, started + group[child.name] - time.monotonic()))  # type: ignore[union-attr]
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop on SIGTERM: SIGKILL", child.name)
                    child.process.kill()  # type: ignore[union-attr]
                    child.process.wait()  # type: ignore[union-attr]
