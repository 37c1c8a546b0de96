"""`swarm status` and `swarm fault`: talk to a running swarm from another terminal, over Zenoh.

Both connect as clients to the router the swarm uses (the embedded default endpoint, or ``--router``) and find
the swarm by its key prefix: ``swarm status`` queries the launcher's ``<prefix>/<run>/launcher/status``
queryable, ``swarm fault`` the proxy's ``<prefix>/<run>/proxy/faults``. With one swarm on the router the run id
is found automatically; with several, give ``--run``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from agents.bus import DEFAULT_ENDPOINT, Bus


def _connection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--router", default=DEFAULT_ENDPOINT, help=f"router endpoint of the swarm ({DEFAULT_ENDPOINT})")
    p.add_argument("--prefix", default="swarm", help="Zenoh key prefix of the swarm")
    p.add_argument("--run", help="run id (needed only when several swarms share the router)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers")


def _query(args: argparse.Namespace, leaf: str, request: dict[str, Any] | None = None) -> list[tuple[str, dict]]:
    run = args.run or "*"
    try:
        bus = Bus(args.router, connect_timeout_s=args.timeout)
    except ConnectionError as exc:
        raise SystemExit(f"swarm: cannot reach a swarm's router at {args.router}: {exc}") from None
    with bus:
        payload = json.dumps(request).encode() if request is not None else b""
        replies = bus.query(f"{args.prefix}/{run}/{leaf}", payload, timeout_s=args.timeout)
    out = []
    for key, body in replies:
        try:
            out.append((key, json.loads(body)))
        except ValueError:
            continue
    if not out:
        raise SystemExit(f"swarm: no running swarm answered on {args.router} under {args.prefix}/{run}/ "
                         f"(is `swarm up` running? a different --router, --prefix or --run?)")
    if len(out) > 1 and args.run is None:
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
