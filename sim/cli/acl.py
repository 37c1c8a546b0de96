"""`swarm acl`: a stock router's logins and default-deny access control for a swarm (``sim.network.acl``'s rules,
the same that `swarm up` loads into its embedded router)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.scenario import LEADER_ID, load_scenario, resolve_scenario
from sim.network.acl import SHIPPED_DICTIONARY, node_user, render, router_config, write_node_credentials


def build_parser() -> argparse.ArgumentParser:
    """`swarm acl`'s command line."""
    p = argparse.ArgumentParser(prog="swarm acl", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", nargs="?", help="ex1, ex2 or a scenario .toml: one identity per node "
                   "(default: per role, as deploy/zenoh/router-acl.json5)")
    p.add_argument("--out", required=True, type=Path, help="directory for router-acl.json5 (and credentials)")
    p.add_argument("--prefix", default="swarm", help="the swarm's key prefix (default swarm)")
    p.add_argument("--run", default="*", help="the run id the rules are for (default *: any run)")
    p.add_argument("--listen", default="tcp/0.0.0.0:7447", help="the router's endpoint")
    p.add_argument("--dictionary", help="users file path written into the config (default: OUT/users.txt with "
                   f"a scenario, {SHIPPED_DICTIONARY} without)")
    p.add_argument("--force", action="store_true", help="replace an existing users.txt (new passwords)")
    return p


def main(argv: list[str] | None = None) -> int:
    """`swarm acl`: write the router config (and, with a scenario, the users file and credentials)."""
    args = build_parser().parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    nodes: list[int] | None = None
    scenario_name = None
    if args.scenario:
        scenario = load_scenario(resolve_scenario(args.scenario))
        scenario_name = scenario.name
        nodes = [LEADER_ID, *(a.id for a in scenario.agents)]
    dictionary = args.dictionary or (str((out / "users.txt").resolve()) if nodes else SHIPPED_DICTIONARY)
    shown = "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]) if a != "--force")
    text = render(router_config(dictionary, args.prefix, nodes, args.listen, args.run), shown, scenario_name, nodes)
    if nodes is not None:
        try:
            clients = write_node_credentials(out, nodes, force=args.force)
        except FileExistsError as exc:
            print(f"swarm acl: error: {exc}", file=sys.stderr)
            return 2
    (out / "router-acl.json5").write_text(text)
    print(f"router config: {out / 'router-acl.json5'} (users file {dictionary})")
    if nodes is not None:
        print(f"users file and client credentials (mode 600): {out / 'users.txt'}, {out / 'clients'}/")
        print("for `swarm up --router ...`: SWARM_ZENOH_CONFIG_PROXY, _RECORDER, _LAUNCHER and _NODE<i> (0 = the "
              "leader) name the files in clients/; a process started by hand takes its file in SWARM_ZENOH_CONFIG")
        if 1 in nodes:
            print(f"  e.g. SWARM_ZENOH_CONFIG_NODE1={clients[node_user(1)]}")
        print(f"  `swarm status` and `swarm fault`: SWARM_ZENOH_CONFIG={clients['admin']} (the only login that may "
              "query the proxy's faults)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
