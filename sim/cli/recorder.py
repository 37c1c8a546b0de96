"""`swarm recorder`: records a running swarm's statuses and fault events, and writes its results at the end.

It persists as it goes (``<out>/recorder.journal``, flushed at least every ``FLUSH_INTERVAL_S``), so a restarted
recorder continues the same log: after declaring its subscriptions it replays its journal and then the
launcher's backlog (``sim.results.journal``): what the dead one had not flushed and what was published while
no recorder listened. The first recorder of a ``swarm up`` run (the launcher says so) starts a new journal; one
started by hand resumes a journal of the same run, scenario, seed, mode and duration.

log.csv and events.jsonl are written as the run goes (``sim.results.stream``). When the results directory
refuses a write (disk full, read-only, failing) the recorder stops recording on purpose (``_stop_recording``):
it keeps every row and event written before, whole, says so in one line and exits ``STORAGE_EXIT_CODE``, which
`swarm up` does not restart; the swarm flies on (the vehicles are not the recorder's).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import sys
import time
from pathlib import Path

from agents.bus import Bus, KeySpace
from agents.kinds import Mode
from agents.runtime import StopFlag, epoch_of
from sim.cli.common import (
    DEFAULT_RUN,
    RECORDING_STOPPED,
    STORAGE_EXIT_CODE,
    RunOptions,
    add_run_arguments,
    configure_logging,
    resolve_run,
    run_command,
)
from sim.network.proxy import REALTIME_END_GRACE_S
from sim.results.completeness import explain_outages
from sim.results.figures import preload as preload_figures
from sim.results.figures import write_figures
from sim.results.journal import JOURNAL_NAME, Journal, backlog_key, iter_backlog
from sim.results.recorder import Recorder
from sim.results.runlog import RunLog, write_summary
from sim.results.stream import StorageError, is_storage_error

log = logging.getLogger("swarm.recorder")

RECORDER_END_GRACE_S = REALTIME_END_GRACE_S + 2.0
"""Realtime with a given epoch: the recorder ends this long after the run (after the proxy, whose last status
it records)."""


FIGURE_MAX_ROWS = 20_000
"""The figures are drawn from at most about this many rows (every k-th of each follower): ~2.7 min of Example 2
at full rate, more than a figure's width shows, and the recorder's memory at the end stays bounded too."""


def build_parser() -> argparse.ArgumentParser:
    """`swarm recorder`'s command line (the run flags are ``sim.cli.common``'s)."""
    p = argparse.ArgumentParser(prog="swarm recorder", description="Record a running swarm's log.")
    add_run_arguments(p)
    p.add_argument("--out", required=True, type=Path, help="results directory (log.csv, summary.json, figures/)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p


class RunEpoch:
    """Realtime: the run's t = 0 on this host's monotonic clock, given (``--epoch``) or heard from the launcher,
    so that a status from a clock ahead of the run's is refused (``Recorder.take``)."""

    def __init__(self, value: float | None) -> None:
        self.value = value

    def on_sample(self, _key: str, payload: bytes) -> None:
        """The launcher's publication on ``KeySpace.epoch`` (the first well-formed one is kept)."""
        ok, value = epoch_of(payload)
        if ok and value is not None and self.value is None:
            self.value = value

    def run_time(self, monotonic_s: float) -> float | None:
        """``monotonic_s`` as run time, None while t = 0 is not known."""
        return None if self.value is None else monotonic_s - self.value


def _run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level, "recorder")
    options = resolve_run(args)
    keys = KeySpace(options.prefix, options.run or DEFAULT_RUN)
    stop = StopFlag().install()
    epoch = RunEpoch(args.epoch if options.mode == Mode.REALTIME and isinstance(args.epoch, float) else None)
    journal = Journal(args.out / JOURNAL_NAME)
    recorder: Recorder | None = None
    try:
        recorder = Recorder(options.scenario, options.seed, options.mode, options.duration_s, out=args.out)
        with Bus(options.router) as bus:
            inbox = _start(args, options, keys, bus, recorder, journal, epoch)
            stop.in_setup = False
            _record(args, options, bus, recorder, journal, epoch, inbox, stop)
        summary = recorder.write(args.out, options.duration_s)
    except OSError as exc:
        if not is_storage_error(exc):
            raise
        return _stop_recording(recorder, journal, args.out, exc, epoch)
    if summary and not args.no_figures:
        try:
            write_figures(recorder.run_log(FIGURE_MAX_ROWS), args.out / "figures")
        except OSError as exc:  # the results are written; a disk that fills now costs only the figures
            if not is_storage_error(exc):
                raise
            log.error("no figures: %s", StorageError(args.out / "figures", exc).line())
    log.info("recorder stopping: %s; %d status rows written to %s", stop.reason, recorder.status_rows, args.out)
    return 0 if summary else 1


def _start(args: argparse.Namespace, options: RunOptions, keys: KeySpace, bus: Bus, recorder: Recorder,
           journal: Journal, epoch: RunEpoch) -> queue.Queue[tuple[str, bytes, float]]:
    """Subscribe, resume the journal and the launcher's backlog, then say it is alive; its inbox."""
    inbox: queue.Queue[tuple[str, bytes, float]] = queue.Queue()
    header = {"run": keys.root, "scenario": options.scenario.name, "seed": options.seed, "mode": options.mode,
              "duration_s": options.duration_s}
    for key in (f"{keys.root}/status/*", keys.events):
        bus.subscribe(key, lambda k, p: inbox.put((k, p, time.monotonic())))
    if options.mode == Mode.REALTIME and epoch.value is None:
        bus.subscribe(keys.epoch, epoch.on_sample)  # the launcher's t = 0 (swarm up), to check statuses' times
    # Subscribed first, then the launcher's backlog: together they miss nothing (overlaps are dropped).
    pages = iter_backlog(bus.query, backlog_key(keys))
    first = next(pages, None)
    starts = first[0].get("recorder_starts", 0) if first is not None else 0
    resume = starts != 1  # the launcher's first recorder starts afresh; a restart or a hand-started one resumes
    recorder.resume(journal.open(header, resume=resume))
    recorder.journal = journal
    recorder.assembly.update(incarnation=max(1, int(starts)) if first is not None else 1,
                             torn_bytes=journal.torn_bytes)
    for _, records in [first, *pages] if first is not None else []:
        recorder.resume(records, from_launcher=True)
    recorder.flush()
    if recorder.assembly["resumed_records"] or recorder.assembly["recovered_from_launcher"]:
        log.warning("recorder resumed: %d records from its journal, %d more from the launcher's backlog",
                    recorder.assembly["resumed_records"], recorder.assembly["recovered_from_launcher"])
    # matplotlib's import (~0.35 s of CPU) while the swarm starts rather than after the run, and before the
    # token: the realtime epoch and the lockstep tick 0 wait for it, so the burst never competes with the
    # run (statuses already queue in the inbox).
    if not args.no_figures:
        preload_figures()
    bus.token(keys.alive("recorder"))
    return inbox


def _record(args: argparse.Namespace, options: RunOptions, bus: Bus, recorder: Recorder, journal: Journal,
            epoch: RunEpoch, inbox: queue.Queue[tuple[str, bytes, float]], stop: StopFlag) -> None:
    """Take what arrives until stopped (or, a realtime run with a known t = 0, until after its end)."""
    # A realtime run with a known t = 0 (a field run, every process given --epoch): end by itself after it,
    # once the proxy has ended too, and write the results (under `swarm up` the launcher stops it instead).
    end_at = (args.epoch + options.duration_s + RECORDER_END_GRACE_S
              if options.mode == Mode.REALTIME and isinstance(args.epoch, float) else None)
    while not stop.stopped:
        if end_at is not None and time.monotonic() > end_at:
            stop.set("end of run")
            break
        try:
            key, payload, received_s = inbox.get(timeout=0.2)
        except queue.Empty:
            recorder.flush()  # idle: everything so far is on disk
            continue
        recorder.take(key, payload, epoch.run_time(received_s))
        recorder.flush_due(time.monotonic())
    time.sleep(0.3)  # the last statuses in flight
    while not inbox.empty():
        key, payload, received_s = inbox.get_nowait()
        recorder.take(key, payload, epoch.run_time(received_s))
    journal.close()


def _stop_recording(recorder: Recorder | None, journal: Journal, out: Path, exc: OSError, epoch: RunEpoch) -> int:
    """The results directory refused a write (full, read-only, failing): stop recording on purpose.

    The journal goes (only a restarted recorder would read it, and none is: ``STORAGE_EXIT_CODE``), which
    makes room for the rows still held back for ordering and for summary.json; log.csv and events.jsonl keep
    every row and event written before, whole. One line says so (here and, from it, the launcher's)."""
    cause = exc.line() if isinstance(exc, StorageError) else StorageError(out, exc).line()
    freed = journal.discard()
    rows = events = 0
    summary_note = "no summary.json"
    if recorder is not None:
        with contextlib.suppress(OSError):
            recorder.stream.flush(everything=True)
        with contextlib.suppress(OSError):
            recorder.event_stream.flush()
        rows, events = recorder.stream.rows_on_disk, recorder.event_stream.on_disk
        if freed:
            try:
                info = recorder.summary_extra()
                info["recorder"]["stopped"] = cause
                since = epoch.run_time(time.monotonic())
                since = recorder.stream.latest_s if since is None else since  # lockstep: the last row's time
                # What was not recorded after it is explained, not lost: the launcher's verdict names the cause.
                explain_outages(info["completeness"], [(since - 1.0, recorder.duration_s)], RECORDING_STOPPED,
                                replace=("lost", "end"))
                write_summary(out, RunLog(recorder.scenario, recorder.seed, recorder.mode).summary(
                    recorder.duration_s, info, stats=recorder.stream.stats))
                summary_note = "summary.json of those rows"
            except OSError:
                pass
    now = epoch.run_time(time.monotonic())
    at = f" at t = {now:.1f} s" if now is not None else ""
    kept = (f"kept {rows} rows in log.csv, {events} events in events.jsonl, {summary_note}" if recorder is not None
            else "nothing recorded")
    line = f"{RECORDING_STOPPED}{at}: {cause}; {kept}; the swarm flies on (the recorder is not restarted)"
    log.error("%s", line)  # the launcher repeats this line (RECORDING_STOPPED)
    return STORAGE_EXIT_CODE


def main(argv: list[str] | None = None) -> int:
    """`swarm recorder`: a bad scenario or an unreachable router is one line on stderr and exit code 1."""
    args = build_parser().parse_args(argv)
    return run_command("swarm recorder", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
