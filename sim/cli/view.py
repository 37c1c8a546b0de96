"""`swarm view [RUN_DIR]`: the page of a running swarm, or of a finished run with a time slider (sim/view/).

Live: the run is found as `swarm status` finds it (``--run-dir``, else the running `swarm up` on ``--router``);
the view connects to its router with the run's admin login (from the run directory, 0700) and prints the page's
address with a fresh admin token (``#token=...``): that address may set faults, the same without the token is
read-only (``--read-only``: no token at all). Finished (RUN_DIR has log.csv and no launcher is running, or
``--replay``): the run is read from its directory. The view is its own process, at a lower CPU priority
(``os.nice(10)`` unless ``--no-nice``), so that neither it nor a slow browser takes time from a follower.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from agents.bus import DEFAULT_ENDPOINT, Bus, KeySpace
from agents.errors import SwarmError
from agents.scenario import load_scenario, resolve_scenario
from sim.cli.admin import _alive, find_run
from sim.export.rundir import RunDirError, read_run
from sim.network.acl import write_secret
from sim.view.model import Timeline, describe
from sim.view.server import ViewServer

log = logging.getLogger("swarm.view")

VIEW_FILE = "view.json"
"""Written (0600) into a live run's directory: the page's address with its token, the view's pid."""


def build_parser() -> argparse.ArgumentParser:
    """`swarm view`'s command line."""
    p = argparse.ArgumentParser(prog="swarm view", description=__doc__.split("\n")[0])
    p.add_argument("run_dir", nargs="?", type=Path, help="a run's output directory (live or finished)")
    p.add_argument("--run-dir", dest="run_dir_flag", type=Path, help="the same, as a flag (as `swarm status`)")
    p.add_argument("--router", help=f"router endpoint of a live swarm (default: the run's, else {DEFAULT_ENDPOINT})")
    p.add_argument("--prefix", help="Zenoh key prefix (default: the run's)")
    p.add_argument("--run", help="run id (default: the run's)")
    p.add_argument("--scenario", help="the run's scenario, a built-in name or .toml (default: the one it reports)")
    p.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    p.add_argument("--replay", action="store_true", help="read RUN_DIR's results even if its launcher still runs")
    p.add_argument("--read-only", action="store_true", help="no admin token: the page cannot set faults")
    p.add_argument("--no-nice", action="store_true", help="keep the normal CPU priority")
    p.add_argument("--log-level", default="WARNING", help="log level (INFO, DEBUG, ...)")
    return p


def _live_source(args: argparse.Namespace, run_dir: Path | None, timeline: Timeline) -> tuple[Any, dict[str, Any]]:
    from sim.view.live import LiveFeed

    record = find_run(run_dir, args.router, args.run) or {}
    router = args.router or record.get("router") or DEFAULT_ENDPOINT
    keys = KeySpace(args.prefix or record.get("prefix") or "swarm", args.run or record.get("run") or "")
    if not keys.run:
        raise SwarmError("no running swarm found: give RUN_DIR (the `swarm up --out` directory) or --run")
    try:
        bus = Bus(router, connect_timeout_s=5.0, config_file=record.get("admin"))
    except ConnectionError as exc:
        raise SwarmError(f"cannot reach the swarm's router at {router}: {exc}") from None
    replies = bus.query(f"{keys.root}/launcher/status", b"", timeout_s=5.0)
    try:
        status = json.loads(replies[0][1]) if replies else {}
    except ValueError:
        status = {}
    name = args.scenario or status.get("scenario")
    if not name:
        bus.close()
        raise SwarmError(f"the launcher of {keys.root} did not answer: give --scenario")
    scenario = load_scenario(resolve_scenario(name))
    feed = LiveFeed(scenario, keys, bus, timeline).start()
    meta = describe(scenario, source="live", mode=str(status.get("mode", "")), run=keys.run,
                    writable=not args.read_only)
    return feed, meta


def serve(server: ViewServer, stop: threading.Event) -> None:
    """Serve until ``stop`` is set."""
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="view-http",
                              daemon=True)
    thread.start()
    stop.wait()
    server.shutdown()
    server.server_close()


def main(argv: list[str] | None = None) -> int:
    """`swarm view`: serves until SIGINT/SIGTERM (then 0)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s view %(levelname)s %(message)s")
    if not args.no_nice:
        os.nice(10)
    if not 0 <= args.port <= 65535:
        raise SwarmError(f"--port must be 0..65535, got {args.port}")
    run_dir = args.run_dir or args.run_dir_flag
    record = find_run(run_dir, args.router, args.run) if run_dir is not None else None
    finished = run_dir is not None and (run_dir / "log.csv").is_file() and (
        args.replay or not _alive((record or {}).get("pid")))
    timeline = Timeline()
    if finished:
        from sim.view.replay import ReplayFeed

        try:
            run = read_run(run_dir, args.scenario)
        except RunDirError as exc:
            raise SwarmError(str(exc)) from None
        feed: Any = ReplayFeed(run, timeline)
        meta = describe(run.scenario, source="replay", mode=run.mode, run=run_dir.name, writable=False)
        token = None
    else:
        feed, meta = _live_source(args, run_dir, timeline)
        token = None if args.read_only else secrets.token_urlsafe(32)
    stop = threading.Event()
    reason = {"why": ""}

    def on_signal(signum: int, _frame: object) -> None:
        reason["why"] = f"signal {signal.Signals(signum).name}"
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        server = ViewServer(args.port, meta, timeline, feed, token)
    except OSError as exc:
        feed.close()
        raise SwarmError(f"cannot listen on 127.0.0.1:{args.port}: {exc.strerror}") from None
    where = "finished run" if finished else f"live run {meta['run']}"
    print(f"swarm view: {where}: {server.url()}", flush=True)
    if token:
        print(f"swarm view: read-only: {server.url(with_token=False)} (the address above can set faults: keep it "
              "to yourself)", flush=True)
        if run_dir is not None:
            try:
                write_secret(run_dir / VIEW_FILE, json.dumps({"url": server.url(), "pid": os.getpid()}) + "\n")
            except OSError as exc:
                log.warning("cannot write %s: %s", run_dir / VIEW_FILE, exc)
    try:
        serve(server, stop)
    finally:
        feed.close()
        if token and run_dir is not None and (run_dir / VIEW_FILE).is_file():
            (run_dir / VIEW_FILE).unlink(missing_ok=True)
    print(f"swarm view: stopped ({reason['why'] or 'stopped'})", file=sys.stderr, flush=True)
    return 0


def start_viewer(out: Path, scenario_path: Path) -> subprocess.Popen[bytes]:
    """`swarm up --view`: the view of the run in ``out`` as a process of its own (its address on the launcher's
    stdout, its log in ``out/logs/view.log``), killed with the launcher (PR_SET_PDEATHSIG)."""
    from sim.sitl.fleet import die_with_parent

    log_path = out / "logs" / "view.log"
    log_path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    descriptor = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    with os.fdopen(descriptor, "ab") as handle:
        return subprocess.Popen([sys.executable, "-m", "sim.cli.view", "--run-dir", str(out), "--scenario",
                                 str(scenario_path)], stderr=handle, stdin=subprocess.DEVNULL,
                                preexec_fn=die_with_parent)


def stop_viewer(process: subprocess.Popen[bytes] | None) -> None:
    """Stop a ``start_viewer`` process: SIGTERM, then SIGKILL after 3 s."""
    if process is None or process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=3.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


if __name__ == "__main__":
    from sim.cli.common import run_command

    sys.exit(run_command("swarm view", lambda: main()))
