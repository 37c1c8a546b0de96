"""The view's HTTP server (stdlib ``http.server``, loopback only): the page, its data, and fault requests.

  GET  /                    the page (``static/index.html``); its scripts and style from ``/static/`` only
  GET  /api/meta            the run's description (``sim.view.model.describe``)
  GET  /api/data?since=N    the samples numbered above N and the run's current state (``snapshot``)
  POST /api/fault           a `swarm fault set|clear` request, with header ``X-Swarm-Token: <token>``

Who may do what: anyone who can reach 127.0.0.1:PORT may read (the page is read-only without the token); setting
or clearing a fault needs the token, a random 32-byte secret made at start and known only to whoever started the
view (it is in the URL it prints, after ``#``, so the browser never sends it in a Referer or a request line).
Against DNS rebinding every request's ``Host`` must be this server's own loopback name (127.0.0.1:PORT or
localhost:PORT), and a POST's ``Origin``, when the browser sends one, its own origin; a POST must be JSON
(``Content-Type: application/json``, which a cross-site form cannot send), at most ``MAX_BODY`` bytes, an
object with only the fields `swarm fault` sends; the proxy then applies `swarm fault`'s rules to it.
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import re
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

from sim.network.fate import KNOBS
from sim.view.model import Timeline

log = logging.getLogger(__name__)

MAX_BODY = 4096
STATIC = {"index.html": "text/html; charset=utf-8", "view.js": "text/javascript; charset=utf-8",
          "plots.js": "text/javascript; charset=utf-8", "view.css": "text/css; charset=utf-8"}
"""The only files served (package data of sim.view, read once)."""
FAULT_NUMBERS = (*KNOBS, "weight_scale", "cut_s")
"""The numeric fields of a `swarm fault set` request (sim.cli.admin.fault_main builds the same)."""
EDGE = re.compile(r"^(all|\d{1,4}-\d{1,4})$")
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
                               "img-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer", "Cache-Control": "no-store",
    "X-Frame-Options": "DENY",
}


class FaultRequestInvalid(ValueError):
    """A fault request the view refuses before the proxy sees it."""


class Feed(Protocol):
    """What the server needs of a live or finished run (``LiveFeed``, ``ReplayFeed``)."""

    def snapshot(self) -> dict[str, Any]: ...

    def fault(self, request: dict[str, Any]) -> dict[str, Any]: ...


def check_fault_request(body: Any, edges: set[str]) -> dict[str, Any]:
    """The `swarm fault` request in a POST body, or FaultRequestInvalid: {"op": "set"|"clear", "edge": "J-I"|"all",
    and for set the numeric fields of ``FAULT_NUMBERS`` (finite numbers, not booleans)}."""
    if not isinstance(body, dict):
        raise FaultRequestInvalid("a fault request is a JSON object")
    op, edge = body.get("op"), body.get("edge")
    if op not in ("set", "clear"):
        raise FaultRequestInvalid(f"op must be set or clear, got {op!r}")
    if not isinstance(edge, str) or not EDGE.match(edge) or (edge != "all" and edge not in edges):
        raise FaultRequestInvalid(f"unknown edge {edge!r}; edges are {', '.join(sorted(edges))}, or all")
    request: dict[str, Any] = {"op": op, "edge": edge}
    allowed = {"op", "edge", *(FAULT_NUMBERS if op == "set" else ())}
    unknown = sorted(set(body) - allowed)
    if unknown:
        raise FaultRequestInvalid(f"unknown field(s) for {op}: {', '.join(map(str, unknown))[:200]}")
    for name in FAULT_NUMBERS:
        value = body.get(name)
        if op != "set" or value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise FaultRequestInvalid(f"{name} must be a finite number, got {value!r}"[:200])
        request[name] = float(value)
    return request


class ViewServer(ThreadingHTTPServer):
    """The HTTP server of one view (module docstring); ``port`` 0 picks a free one."""

    daemon_threads = True

    def __init__(self, port: int, meta: dict[str, Any], timeline: Timeline, feed: Feed, token: str | None) -> None:
        super().__init__(("127.0.0.1", port), _Handler)
        self.meta = meta
        self.timeline = timeline
        self.feed = feed
        self.token = token
        self.edges = {e["name"] for e in meta["edges"]}
        self.static = {name: resources.files("sim.view").joinpath("static", name).read_bytes() for name in STATIC}
        self.fault_lock = threading.Lock()

    @property
    def port(self) -> int:
        """The port it listens on."""
        return int(self.server_address[1])

    def hosts(self) -> set[str]:
        """The Host headers it answers (DNS rebinding: any other name is refused)."""
        return {f"127.0.0.1:{self.port}", f"localhost:{self.port}"}

    def url(self, with_token: bool = True) -> str:
        """The page's address, with the admin token after '#' when there is one and ``with_token``."""
        base = f"http://127.0.0.1:{self.port}/"
        return f"{base}#token={self.token}" if with_token and self.token else base


class _Handler(BaseHTTPRequestHandler):
    server: ViewServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s " + format, self.client_address[0], *args)

    def _send(self, status: HTTPStatus, body: bytes, content_type: str = "application/json") -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for name, value in SECURITY_HEADERS.items():
            self.send_header(name, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj: Any, status: HTTPStatus = HTTPStatus.OK) -> None:
        self._send(status, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode())

    def _host_ok(self) -> bool:
        if self.headers.get("Host") in self.server.hosts():
            return True
        self._json({"ok": False, "error": "wrong Host"}, HTTPStatus.MISDIRECTED_REQUEST)
        return False

    def do_GET(self) -> None:
        """The page, its files, its data."""
        if not self._host_ok():
            return
        url = urlsplit(self.path)
        if url.path == "/":
            self._send(HTTPStatus.OK, self.server.static["index.html"], STATIC["index.html"])
        elif url.path.startswith("/static/") and url.path[len("/static/"):] in STATIC:
            name = url.path[len("/static/"):]
            self._send(HTTPStatus.OK, self.server.static[name], STATIC[name])
        elif url.path == "/api/meta":
            self._json(self.server.meta)
        elif url.path == "/api/data":
            since = parse_qs(url.query).get("since", ["0"])[0]
            if not since.isdigit() or len(since) > 12:
                self._json({"ok": False, "error": "since must be a sample number"}, HTTPStatus.BAD_REQUEST)
                return
            samples = self.server.timeline.since(int(since))
            self._json({"seq": samples[-1]["seq"] if samples else int(since), "samples": samples,
                        "state": self.server.feed.snapshot()})
        else:
            self._json({"ok": False, "error": "not found"}, HTTPStatus.NOT_FOUND)

    do_HEAD = do_GET

    def do_POST(self) -> None:
        """A fault request (module docstring: token, Origin, JSON)."""
        if not self._host_ok():
            return
        if urlsplit(self.path).path != "/api/fault":
            self._json({"ok": False, "error": "not found"}, HTTPStatus.NOT_FOUND)
            return
        origin = self.headers.get("Origin")
        if origin is not None and origin not in {f"http://{h}" for h in self.server.hosts()}:
            self._json({"ok": False, "error": "cross-origin request refused"}, HTTPStatus.FORBIDDEN)
            return
        token = self.headers.get("X-Swarm-Token", "")
        if not self.server.token or not hmac.compare_digest(token.encode(), self.server.token.encode()):
            self._json({"ok": False, "error": "read-only: setting faults needs the run's admin token "
                        "(the URL `swarm view` printed)"}, HTTPStatus.FORBIDDEN)
            return
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            self._json({"ok": False, "error": "a fault request is application/json"},
                       HTTPStatus.UNSUPPORTED_MEDIA_TYPE)
            return
        length = self.headers.get("Content-Length", "")
        if not length.isdigit() or int(length) > MAX_BODY:
            self._json({"ok": False, "error": f"a fault request has a Content-Length of at most {MAX_BODY}"},
                       HTTPStatus.REQUEST_ENTITY_TOO_LARGE)
            return
        try:
            request = check_fault_request(json.loads(self.rfile.read(int(length)) or b"null"), self.server.edges)
        except (FaultRequestInvalid, ValueError, RecursionError) as exc:
            self._json({"ok": False, "error": str(exc)[:300]}, HTTPStatus.BAD_REQUEST)
            return
        with self.server.fault_lock:
            reply = self.server.feed.fault(request)
        log.warning("fault request from the page: %s -> %s", request,
                    "ok" if reply.get("ok") else reply.get("error"))
        self._json(reply, HTTPStatus.OK if reply.get("ok") else HTTPStatus.CONFLICT)
