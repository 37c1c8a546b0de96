"""A run directory of `swarm up`: private to its user, locked while its run lasts, and where the router listens.

What a run directory holds is the run's credentials (``secrets/``), its signed MAVLink logs, the proxy's saved
faults and, for a local run, the embedded router's socket. So (docs/architecture.md, "Secure by default"):

- it is claimed before anything in it is touched (``claim_run_dir``): refused if another user owns it or anyone
  else can write it (that user could have read or planted the files a run trusts), made 0700, and locked with
  ``flock`` on ``swarm.lock`` for as long as the launcher lives (the kernel drops the lock when it dies, even by
  SIGKILL); a second `swarm up` on the same directory is refused in one line naming the pid that holds it,
  before it deletes or rewrites anything; and it must take a first write (``probe_writable``): a read-only,
  full or failing directory is one line at start, before any process starts;
- every file a run creates is 0600 and every directory 0700 whatever the caller's umask (``PRIVATE_UMASK``,
  set by `swarm up` for itself and, inherited, for every child);
- a local run's embedded router listens on a Unix socket inside it (``local_router_endpoint``): no other user
  of the host can even connect (the directory is 0700), so no login is needed to keep them out, and a flood of
  held-open TCP connections cannot lock the run's own processes out of their router.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import stat
import tempfile
from pathlib import Path

from agents.errors import SwarmError

LOCK_FILE = "swarm.lock"
"""Held (``flock``, exclusive) by the launcher of the run that uses the directory; it holds that launcher's pid."""
ROUTER_SOCKET = "router.sock"
"""The embedded router's Unix socket in a local run's directory."""
PRIVATE_UMASK = 0o077
"""`swarm up`'s umask, inherited by its children: files 0600, directories 0700 at most."""
UNIX_SOCKET_MAX_BYTES = 100
"""A Unix socket's path must fit ``sun_path`` (108 bytes on Linux, less elsewhere): longer ones go elsewhere."""
UNIX_PREFIX = "unixsock-stream/"
"""Zenoh's locator prefix for a Unix stream socket."""


class RunDirLock:
    """The claim on a run directory: an open, ``flock``-ed ``swarm.lock``; ``release`` (or exiting) drops it."""

    def __init__(self, directory: Path, descriptor: int) -> None:
        self.directory = directory
        self._descriptor: int | None = descriptor

    def release(self) -> None:
        """Unlock and close (idempotent); the process's exit does the same."""
        if self._descriptor is not None:
            with contextlib.suppress(OSError):
                os.close(self._descriptor)
            self._descriptor = None

    def __enter__(self) -> RunDirLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _holder(descriptor: int) -> str:
    """The pid written in a held lock file (``?`` if it has none yet)."""
    with contextlib.suppress(OSError, ValueError):
        text = os.pread(descriptor, 32, 0).decode().strip()
        if text.isdigit():
            return text
    return "?"


def check_private(path: Path, what: str) -> os.stat_result:
    """``path``'s status if it is a directory of this user that nobody else can write; else ``SwarmError``."""
    info = path.stat()
    if not stat.S_ISDIR(info.st_mode):
        raise SwarmError(f"{what} {path} is not a directory")
    if info.st_uid != os.geteuid():
        raise SwarmError(f"{what} {path} belongs to another user (uid {info.st_uid}), who can read and replace "
                         f"what a run keeps there: give --out a directory of your own")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise SwarmError(f"{what} {path} can be written by others (mode {stat.S_IMODE(info.st_mode):o}), who could "
                         f"have planted files in it: `chmod 700 {path}` if they did not, or give another --out")
    return info


PROBE_BYTES = 64 * 1024
"""``probe_writable`` writes this much: a directory that cannot take it cannot take a run's first rows."""


def probe_writable(directory: Path) -> None:
    """Write (and remove) a small file in ``directory``: ``OSError`` if it is read-only, full or failing."""
    probe = directory / ".swarm-write-probe"
    try:
        descriptor = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
        try:
            view = memoryview(bytes(PROBE_BYTES))
            while view:
                view = view[os.write(descriptor, view):]
            os.fsync(descriptor)  # a filesystem that only refuses at writeback says so now
        finally:
            os.close(descriptor)
    finally:
        probe.unlink(missing_ok=True)


def claim_run_dir(directory: Path) -> RunDirLock:
    """Create (0700) or check ``directory`` and lock it for this process (module docstring); ``SwarmError``, one
    line, if another user owns it, anyone else can write it, or a running `swarm up` holds it."""
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        check_private(directory, "results directory")
        os.chmod(directory, 0o700)
        descriptor = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    except OSError as exc:
        raise SwarmError(f"results directory {directory}: {exc.strerror or exc}") from None
    try:
        if os.fstat(descriptor).st_uid != os.geteuid():
            raise SwarmError(f"{directory / LOCK_FILE} belongs to another user: give --out a directory of your own")
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SwarmError(f"results directory {directory} is in use by a running `swarm up` (pid "
                             f"{_holder(descriptor)}): stop it, or give this run another --out") from None
        os.fchmod(descriptor, 0o600)
        os.ftruncate(descriptor, 0)
        try:  # the first write of the run: a full disk is said here, before any process starts
            os.pwrite(descriptor, f"{os.getpid()}\n".encode(), 0)
            probe_writable(directory)
        except OSError as exc:
            raise SwarmError(f"results directory {directory} cannot be written: {exc.strerror or exc}") from None
    except BaseException:
        os.close(descriptor)
        raise
    return RunDirLock(directory, descriptor)


def local_router_endpoint(directory: Path, run_id: str) -> str:
    """The Zenoh endpoint of a local run's embedded router: a Unix socket in its (private) run directory, or, if
    that path is too long for a socket, ``<run_id>.sock`` in this user's private ``ado-swarm-<uid>`` directory
    under the system's temporary directory (pure: ``prepare_socket`` makes and checks the directory)."""
    path = directory.absolute() / ROUTER_SOCKET
    if len(os.fsencode(path)) > UNIX_SOCKET_MAX_BYTES:
        path = Path(tempfile.gettempdir()) / f"ado-swarm-{os.geteuid()}" / f"{run_id}.sock"
    return f"{UNIX_PREFIX}{path}"


def prepare_socket(endpoint: str) -> None:
    """Before the router binds a Unix socket: its directory exists, is this user's and private (else
    ``SwarmError``), and a socket file left by a dead router (nothing accepts on it) is removed."""
    path = unix_socket_path(endpoint)
    if path is None:
        return
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        check_private(path.parent, "router socket directory")
        os.chmod(path.parent, 0o700)
        if path.exists() and not unix_accepts(path, timeout_s=0.5):
            path.unlink()
    except OSError as exc:
        raise SwarmError(f"router socket {path}: {exc.strerror or exc}") from None


def unix_accepts(path: Path, timeout_s: float) -> bool:
    """Whether something accepts connections on the Unix socket ``path`` now."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.settimeout(timeout_s)
        try:
            probe.connect(os.fspath(path))
            return True
        except OSError:
            return False


def unix_socket_path(endpoint: str) -> Path | None:
    """The socket path of a ``unixsock-stream/PATH`` endpoint (None for any other)."""
    if not endpoint.startswith(UNIX_PREFIX):
        return None
    return Path(endpoint[len(UNIX_PREFIX):].split("?", 1)[0].split("#", 1)[0])


__all__ = ["LOCK_FILE", "PRIVATE_UMASK", "ROUTER_SOCKET", "RunDirLock", "check_private", "claim_run_dir",
           "local_router_endpoint", "prepare_socket", "unix_accepts", "unix_socket_path"]
