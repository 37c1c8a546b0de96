"""`swarm status` and `swarm fault`: talk to a running swarm from another terminal, over Zenoh.

Both connect as clients to the router the swarm uses and query it: ``swarm status`` the launcher's
``<prefix>/<run>/launcher/status`` queryable, ``swarm fault`` the proxy's ``<prefix>/<run>/proxy/faults``.

A `swarm up` run is secure by default: its router lets only the run's ``admin`` login ask those queries. Both
commands find the run (its id, prefix, router endpoint and the admin's credentials file) in the run's
``swarm.json``: ``--run-dir DIR`` names the run's output directory; without it, the running `swarm up` whose
router (``--router``) and run id (``--run``) match, from the per-user list of running swarms that `swarm up`
keeps (``runs_registry``); else the newest run under ``runs/``. A run found nowhere (``swarm up --insecure``,
a field router) is queried with ``SWARM_ZENOH_CONFIG``'s credentials, if any; with one swarm on the router the
run id is then found automatically (with several, give ``--run``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Any

from agents.bus import DEFAULT_ENDPOINT, Bus
from sim.network.acl import RUN_FILE

REGISTRY_ENV = "SWARM_RUNS_REGISTRY"
"""Overrides the directory of the per-user list of running swarms (tests, several users on one host)."""


def runs_registry() -> Path:
    """The directory where each running `swarm up` leaves its ``swarm.json`` record (removed when it stops)."""
    given = os.environ.get(REGISTRY_ENV)
    if given:
        return Path(given)
    base = os.environ.get("XDG_RUNTIME_DIR") or str(Path.home() / ".cache")
    return Path(base) / "ado-swarm" / "runs"


def register_run(record: dict[str, Any]) -> Path | None:
    """Add a running swarm's record to the registry (owner-only); None if it cannot be written (a warning)."""
    directory = runs_registry()
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        path = directory / f"{record['run']}.json"
        path.write_text(json.dumps(record) + "\n")
        return path
    except OSError as exc:
        print(f"swarm up: warning: cannot register the run in {directory} ({exc.strerror}): give `swarm status` "
              f"and `swarm fault` --run-dir {record['out']}", file=sys.stderr)
        return None


def unregister_run(path: Path | None) -> None:
    """Remove a record ``register_run`` wrote."""
    if path is not None:
        with contextlib.suppress(OSError):
            path.unlink()


def _alive(pid: Any) -> bool:
    if not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def _read_record(path: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and isinstance(record.get("run"), str) else None


def find_run(run_dir: Path | None, router: str | None, run: str | None) -> dict[str, Any] | None:
    """The record of the run to talk to (module docstring), or None.

    ``run_dir``: that run's output directory (an error if it holds no record); else a running swarm from the
    registry matching ``router`` and ``run`` where given (newest first); else the newest record under runs/
    matching them.
    """
    if run_dir is not None:
        record = _read_record(run_dir / RUN_FILE)
        if record is None:
            raise SystemExit(f"swarm: {run_dir / RUN_FILE} is missing or unreadable: is {run_dir} the output "
                             f"directory of a `swarm up` run?")
        return record

    def matches(record: dict[str, Any] | None) -> bool:
        return record is not None and (router is None or record.get("router") == router) and \
            (run is None or record.get("run") == run)

    registry = runs_registry()
    newest_first = sorted(registry.glob("*.json"), key=_mtime, reverse=True) if registry.is_dir() else []
    for path in newest_first:
        record = _read_record(path)
        if record is not None and matches(record) and _alive(record.get("pid")):
            return record
    recent = sorted(Path("runs").glob(f"*/{RUN_FILE}"), key=_mtime, reverse=True)
    for path in recent:
        record = _read_record(path)
        if matches(record):
            return record
    return None


def _connection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-dir", type=Path, help="the output directory of the `swarm up` run (its swarm.json names "
                   "the run, its router and the admin's credentials); default: found (see the module docstring)")
    p.add_argument("--router", help=f"router endpoint of the swarm (default: the run's, else {DEFAULT_ENDPOINT})")
    p.add_argument("--prefix", help="Zenoh key prefix of the swarm (default: the run's, else swarm)")
    p.add_argument("--run", help="run id (default: the run's; needed only when several swarms share the router)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers")


def _query(args: argparse.Namespace, leaf: str, request: dict[str, Any] | None = None) -> list[tuple[str, dict]]:
    record = find_run(args.run_dir, args.router, args.run)
    router = args.router or (record or {}).get("router") or DEFAULT_ENDPOINT
    prefix = args.prefix or (record or {}).get("prefix") or "swarm"
    # A secure run's router answers only its admin, and only on the run's own keys: no wildcard run id then.
    run = args.run or (record or {}).get("run") or "*"
    credentials = (record or {}).get("admin")
    try:
        bus = Bus(router, connect_timeout_s=args.timeout, config_file=credentials)
    except ConnectionError as exc:
        raise SystemExit(f"swarm: cannot reach a swarm's router at {router}: {exc}") from None
    with bus:
        payload = json.dumps(request).encode() if request is not None else b""
        replies = bus.query(f"{prefix}/{run}/{leaf}", payload, timeout_s=args.timeout)
    out = []
    for key, body in replies:
        try:
            out.append((key, json.loads(body)))
        except ValueError:
            continue
    if not out:
        raise SystemExit(f"swarm: no running swarm answered on {router} under {prefix}/{run}/ "
                         f"(is `swarm up` running? a different --run-dir, --router, --prefix or --run?)")
    if len(out) > 1 and run == "*":
        runs = ", ".join(sorted(k.split("/")[1] for k, _ in out))
        raise SystemExit(f"swarm: several swarms answered ({runs}): choose one with --run")
    return out


def status_main(argv: list[str] | None = None) -> int:
    """`swarm status [--json]`."""
    p = argparse.ArgumentParser(prog="swarm status", description="Show a running swarm's status table.")
    _connection_args(p)
    p.add_argument("--json", action="store_true", help="print the raw status as JSON")
    args = p.parse_args(argv)
    ((_, status),) = _query(args, "launcher/status")
    if args.json:
        print(json.dumps(status, indent=2))
        return 0
    from sim.results.status import format_table

    header = (f"run {status['run']}  scenario {status['scenario']}  mode {status['mode']}  seed {status['seed']}\n"
              f"router {status['router']}  keys {status['key_prefix']}/**  elapsed {status['elapsed_s']:.1f} s")
    print(format_table(status["agents"], header))
    print("processes: " + ", ".join(f"{name} pid {info['pid'] or '-'} (restarts {info['restarts']})"
                                    for name, info in status["processes"].items()))
    proxy = status.get("proxy") or {}
    if proxy:
        print(f"messages: received {proxy.get('received', 0)}, forwarded {proxy.get('forwarded', 0)}, "
              f"dropped by fault {proxy.get('dropped_by_fault', {})}, rejected {proxy.get('rejected', {})}")
    return 0


def _edge_spec(text: str) -> str:
    if text == "all":
        return text
    parts = text.split("-")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"an edge is J-I (the link from J to I, 0 = leader), got {text!r}")
    return text


def fault_main(argv: list[str] | None = None) -> int:
    """`swarm fault set|clear|list`."""
    p = argparse.ArgumentParser(prog="swarm fault", description="Inject or clear link faults in a running swarm.")
    sub = p.add_subparsers(dest="op", required=True)
    s = sub.add_parser("set", help="set a fault on an edge (or all edges)")
    s.add_argument("--edge", required=True, type=_edge_spec, help="J-I: the link from J to I (0 = leader), or all")
    s.add_argument("--drop", type=float, help="probability a message is lost, in [0, 1]")
    s.add_argument("--delay-ms", type=float, help="added delay (ms)")
    s.add_argument("--jitter-ms", type=float, help="delay jitter, uniform +- (ms)")
    s.add_argument("--weight-scale", type=float, help="fading: the edge weight times K, K in (0, 1] (Assumption 2)")
    s.add_argument("--cut-s", type=float, help="outage: nothing passes for S seconds")
    s.add_argument("--duplicate", type=float, help="probability a message is delivered twice")
    s.add_argument("--reorder", type=float, help="probability a message is held back past its successor")
    s.add_argument("--corrupt", type=float, help="probability a payload is corrupted")
    c = sub.add_parser("clear", help="clear runtime faults")
    group = c.add_mutually_exclusive_group(required=True)
    group.add_argument("--edge", type=_edge_spec)
    group.add_argument("--all", action="store_true")
    ls = sub.add_parser("list", help="list edges, their weights and active faults")
    ls.add_argument("--json", action="store_true")
    for q in (s, c, ls):
        _connection_args(q)
    args = p.parse_args(argv)
    if args.op == "set":
        request: dict[str, Any] = {"op": "set", "edge": args.edge}
        for name in ("drop", "delay_ms", "jitter_ms", "weight_scale", "cut_s", "duplicate", "reorder", "corrupt"):
            if getattr(args, name) is not None:
                request[name] = getattr(args, name)
    elif args.op == "clear":
        request = {"op": "clear", "edge": "all" if args.all else args.edge}
    else:
        request = {"op": "list"}
    ((_, reply),) = _query(args, "proxy/faults", request)
    if not reply.get("ok"):
        print(f"swarm fault: refused: {reply.get('error')}", file=sys.stderr)
        return 2
    if args.op == "list" and getattr(args, "json", False):
        print(json.dumps(reply, indent=2))
        return 0
    print(f"t = {reply['t_s']:.2f} s ({reply['mode']})")
    print(f"{'edge':>6} {'nominal':>8} {'weight':>8} {'scale':>6}  network fault now")
    for e in reply["edges"]:
        net = e["network_now"]
        text = "-" if net is None else ", ".join(
            f"{k}={v}" for k, v in net.items() if v not in (0.0, False, None)) or "-"
        weights = f"{e['nominal_weight']:8.3f} {e['weight_now']:8.3f} {e['runtime_weight_scale']:6.3f}"
        print(f"{e['edge']:>6} {weights}  {text}")
    return 0


main = status_main
