"""Several "hosts" on one machine: network namespaces joined by a bridge, without root.

``unshare -rnmp --fork`` gives a new user namespace in which we are root, a network namespace (host A), a mount
namespace (so that ``ip netns`` may mount a private ``/run``) and a PID namespace (when its first process ends,
whatever is left in it is killed: nothing outlives a test). Inside it a bridge ``br0`` carries
``10.77.0.1/24`` for host A; each further host is an ``ip netns`` namespace whose ``eth0`` (one end of a veth
pair, the other end enslaved to the bridge) carries ``10.77.0.<n>``. Every host has its own loopback, its own
interfaces and routes and nothing else: processes share the machine's clocks, file system and CPUs.

A plan names the processes of each host; one shell script sets up the network, starts them (stdout and stderr
of each to ``<dir>/<name>.log``), waits for every one and writes its exit status to ``<dir>/<name>.rc``.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

SUBNET = "10.77.0"
HOST_A = "a"
"""The namespace the outer ``unshare`` creates: the bridge's side, address ``10.77.0.1``."""


def address(host: str, hosts: Sequence[str]) -> str:
    """The IPv4 address of ``host`` (``hosts`` in order: the first is host A, ``.1``)."""
    return f"{SUBNET}.{list(hosts).index(host) + 1}"


def unavailable() -> str | None:
    """Why namespaces cannot be used here (None if they can): ``unshare`` or ``ip`` missing, or refused."""
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed"
    probe = subprocess.run(
        ["unshare", "-rnmp", "--fork", "sh", "-c",
         "mount -t tmpfs tmpfs /run && ip link add br0 type bridge && ip netns add probe"],
        capture_output=True, text=True, timeout=20)
    if probe.returncode != 0:
        return ("unprivileged user + network + mount namespaces are not allowed here "
                f"(`unshare -rnm` with a bridge and `ip netns add` failed: {probe.stderr.strip()[:200]})")
    return None


@dataclass(frozen=True)
class Process:
    """One process of a plan: a name (its log and exit-status files) and its command line."""

    name: str
    argv: Sequence[str]
    delay_s: float = 0.0
    """Seconds after the network is up before it starts (e.g. a router before its clients)."""


def script(plan: Mapping[str, Sequence[Process]], out: Path, cwd: Path) -> str:
    """The shell script that builds the hosts of ``plan`` (host A first) and runs their processes."""
    hosts = list(plan)
    if hosts[0] != HOST_A:
        raise ValueError(f"the first host must be {HOST_A!r}")
    lines = [
        "set -eu",
        "mount -t tmpfs tmpfs /run",  # ip netns keeps its mounts under /run/netns: ours, private
        "ip link set lo up",
        "ip link add br0 type bridge",
        f"ip addr add {address(HOST_A, hosts)}/24 dev br0",
        "ip link set br0 up",
    ]
    for host in hosts[1:]:
        lines += [
            f"ip netns add {host}",
            f"ip link add v{host} type veth peer name eth0 netns {host}",
            f"ip link set v{host} master br0 up",
            f"ip netns exec {host} ip link set lo up",
            f"ip netns exec {host} ip addr add {address(host, hosts)}/24 dev eth0",
            f"ip netns exec {host} ip link set eth0 up",
        ]
    lines += [f"cd {shlex.quote(str(cwd))}", "set +e", "pids=''"]
    for host, processes in plan.items():
        prefix = "" if host == HOST_A else f"ip netns exec {host} "
        for p in processes:
            log = shlex.quote(str(out / f"{p.name}.log"))
            rc = shlex.quote(str(out / f"{p.name}.rc"))
            command = " ".join(shlex.quote(a) for a in p.argv)
            # Each process in a subshell that records its exit status; host B's and C's through ip netns exec.
            lines.append(f"( sleep {p.delay_s}; {prefix}{command} > {log} 2>&1; echo $? > {rc} ) &")
            lines.append("pids=\"$pids $!\"")
    lines += ["for p in $pids; do wait $p; done", "exit 0"]
    return "\n".join(lines) + "\n"


def run(plan: Mapping[str, Sequence[Process]], out: Path, cwd: Path, timeout_s: float) -> subprocess.CompletedProcess:
    """Run ``plan`` in fresh namespaces and wait for every process. After ``timeout_s`` the outer ``unshare`` is
    killed, ``--kill-child`` kills the script, the PID namespace's first process, and the kernel every process
    left in the namespace; ``subprocess.TimeoutExpired`` is raised."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "hosts.sh"
    path.write_text(script(plan, out, cwd))
    return subprocess.run(["unshare", "-rnmp", "--fork", "--kill-child", "sh", str(path)], capture_output=True,
                          text=True, timeout=timeout_s)


def exit_status(out: Path, name: str) -> int | None:
    """The exit status a process of the plan wrote (None if it has not ended)."""
    path = out / f"{name}.rc"
    return int(path.read_text().strip()) if path.exists() and path.read_text().strip() else None
