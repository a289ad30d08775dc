"""The monitor's HTTP server on 127.0.0.1: one page, its scripts, its data, STOP. Every request needs the token.

The token comes as ``?token=`` (the URL printed at start) or the ``X-RTHS-Token`` header (what the
page's script sends). Without it: 401; a wrong one: 403. A live page reads ``/api/stream``: one
kept-open response (server-sent events) that carries each datagram's new samples as it arrives,
instead of a request per update (a poll cost the niced monitor a request to parse and the page a
round trip, ~15-95 ms here under load). STOP (``POST /api/stop``) exists only over a
live feed and does the one thing Ctrl-C does: it sets the loop's stop event (the graded ramp-out).
"""
from __future__ import annotations

import json
import logging
import secrets
import socket
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from controller.monitor import channel
from controller.monitor.live import LiveFeed
from controller.monitor.replay import RunReplay
from rths_common.errors import BusError

log = logging.getLogger(__name__)

STATIC = {"index.html": "text/html; charset=utf-8", "monitor.js": "text/javascript; charset=utf-8",
          "uPlot.iife.min.js": "text/javascript; charset=utf-8", "uPlot.min.css": "text/css; charset=utf-8"}


STREAM_IDLE_S = 5.0  # with no datagram for this long, a stream sends a comment line


def _static(name: str) -> bytes:
    return resources.files("controller.monitor").joinpath("static", name).read_bytes()


class MonitorServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, port: int, token: str, source: LiveFeed | RunReplay):
        self.token = token
        self.source = source
        self.files = {name: _static(name) for name in STATIC}
        try:
            super().__init__(("127.0.0.1", port), _Handler)
        except OSError as err:
            raise BusError(f"cannot serve on 127.0.0.1:{port} ({err.strerror}); --port 0 takes a free port") from err

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/?token={self.token}"


class _Handler(BaseHTTPRequestHandler):
    server: MonitorServer
    protocol_version = "HTTP/1.1"  # one kept-alive connection per page for its polls
    # headers and body go out as two writes: with Nagle's algorithm the body waited for the browser's
    # delayed ACK (~40 ms per poll, the page drew 7-11 times a second instead of 25)
    disable_nagle_algorithm = True

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base class's name)
        log.debug("%s " + format, self.address_string(), *args)

    def _authorized(self, query: dict[str, list[str]]) -> bool:
        given = self.headers.get("X-RTHS-Token") or (query.get("token") or [""])[0]
        if not given:
            self._send(HTTPStatus.UNAUTHORIZED, b"token required: open the URL rths monitor printed\n")
            return False
        if not secrets.compare_digest(given.encode(), self.server.token.encode()):
            self._send(HTTPStatus.FORBIDDEN, b"wrong token\n")
            return False
        return True

    def _send(self, status: HTTPStatus, body: bytes, ctype: str = "text/plain; charset=utf-8") -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, data: Any, status: HTTPStatus = HTTPStatus.OK) -> None:
        self._send(status, json.dumps(data, allow_nan=False).encode(), "application/json")

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if not self._authorized(query):
            return
        path = url.path
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, self.server.files["index.html"], STATIC["index.html"])
        elif path.startswith("/static/") and path[8:] in STATIC:
            self._send(HTTPStatus.OK, self.server.files[path[8:]], STATIC[path[8:]])
        elif path == "/api/state":
            src = self.server.source
            try:
                t = float(query["t"][0]) if "t" in query else None
                after = float(query["after"][0]) if "after" in query else None
                run_id = int(query["run"][0]) if "run" in query else None
            except ValueError:
                self._send(HTTPStatus.BAD_REQUEST, b"expected t and after in seconds, run an integer\n")
                return
            self._json(src.view(t) if isinstance(src, RunReplay) else src.view(after, run_id))
        elif path == "/api/stream":
            src = self.server.source
            if not isinstance(src, LiveFeed):
                self._send(HTTPStatus.CONFLICT, b"a finished run has no stream: read /api/state?t=\n")
                return
            try:
                after = float(query["after"][0]) if "after" in query else None
                run_id = int(query["run"][0]) if "run" in query else None
            except ValueError:
                self._send(HTTPStatus.BAD_REQUEST, b"expected after in seconds, run an integer\n")
                return
            self._stream(src, after, run_id)
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n")

    def _stream(self, feed: LiveFeed, after: float | None, run_id: int | None) -> None:
        """Server-sent events: after each datagram, the samples the page lacks (a slow page's socket
        fills, this thread waits in ``write``, and the next event carries everything since: a slow
        browser loses updates, it never queues them here)."""
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.close_connection = True  # no length: the response ends when the connection does
        seen = -2
        try:
            while feed.running:
                received = feed.wait_for(seen, STREAM_IDLE_S)
                if received == seen:
                    self.wfile.write(b": idle\n\n")  # a comment: finds a page that went away
                    continue
                view = feed.view(after, run_id)
                new_run = view["run_id"] != run_id
                seen, run_id = view["seq"], view["run_id"]
                t = view["series"].get("t_s")
                if t:
                    after = t[-1]
                elif new_run:
                    after = None
                self.wfile.write(b"data: " + json.dumps(view, allow_nan=False).encode() + b"\n\n")
        except OSError:  # the page closed or reloaded (BrokenPipe, ConnectionReset)
            pass

    def do_POST(self) -> None:  # noqa: N802
        url = urlsplit(self.path)
        if not self._authorized(parse_qs(url.query)):
            return
        length = int(self.headers.get("Content-Length") or 0)
        if length:
            self.rfile.read(min(length, 4096))
        if url.path != "/api/stop":
            self._send(HTTPStatus.NOT_FOUND, b"not found\n")
        elif not isinstance(self.server.source, LiveFeed):
            self._json({"stop": False, "why": "a finished run has nothing to stop"}, HTTPStatus.CONFLICT)
        elif self.server.source.stop():
            log.warning("STOP requested from the page")
            self._json({"stop": True})
        else:
            self._json({"stop": False, "why": "no controller has published yet"}, HTTPStatus.CONFLICT)


def open_live(http_port: int, discovery: Path | None = None) -> tuple[MonitorServer, Path]:
    """A live monitor: its UDP socket, token, discovery file and HTTP server (not yet serving)."""
    path = discovery or channel.discovery_path()
    token = channel.new_token()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("127.0.0.1", 0))
    feed = LiveFeed(sock, token)
    try:
        server = MonitorServer(http_port, token, feed)
    except BusError:
        sock.close()
        raise
    channel.write_discovery(path, sock.getsockname()[1], token, server.url.split("?")[0])
    feed.start()
    return server, path


def open_replay(run_dir: Path, http_port: int) -> MonitorServer:
    return MonitorServer(http_port, channel.new_token(), RunReplay(run_dir))
