"""The dashboard's web server: one page, its static files, and the fleet pushed as server-sent events.

Standard library only (``http.server``, one thread per connection): the dashboard runs wherever the
coordinator does, offline, with nothing to install. It listens on 127.0.0.1 by default and asks for
an access token, printed in the URL: the page passes it on (query ``token``, then a cookie), every
other request without it gets 403.

Routes
------
``/``                 the page (``static/index.html``)
``/static/…``         its scripts, styles and the vendored charting library (uPlot, MIT)
``/api/meta``         the fleet, its agents (the grid's order), comfort band, live or replay
``/api/history``      frames so far (a replay: every frame, with its grid) and events
``/api/stream``       server-sent events: one ``frame`` message every ``period_s`` — the latest frame
                      with its grid and the events since the last message, batched so that a page
                      keeps up with 10,000 agents (one message of a few kB per period)
``/healthz``          ``ok`` (no token)

**Bounded**: every socket has a timeout (``timeout_s``: a client that sends nothing, or stops
reading its stream, is dropped), at most ``max_clients`` connections are served at once (beyond,
``503`` at once, without a thread; counted ``refused``), and the token never reaches a log (the URL
is printed on stdout only; request lines are logged with the token masked). An error in one request
is logged and counted (``errors``); the frame clock survives a bad record; if the serving thread
ends anyway, :meth:`DashboardServer.healthy` turns False and ``tclfleet dashboard`` exits 1.
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import mimetypes
import re
import secrets
import threading
import time
from http import HTTPStatus
from http.cookies import SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from .board import Board

__all__ = ["DashboardServer", "STATIC"]

log = logging.getLogger("tclfleet.dashboard")
STATIC = Path(__file__).parent / "static"
COOKIE = "tclfleet_token"
MAX_CLIENTS = 32          # connections served at once; beyond, 503
TIMEOUT_S = 15.0          # socket timeout of every connection, s
_TOKEN_RX = re.compile(r"(token=)[^&\s;]+")


def redact(text: str) -> str:
    """``text`` with every ``token=…`` value masked (request lines, URLs, cookies)."""
    return _TOKEN_RX.sub(r"\1***", text)


class _Server(ThreadingHTTPServer):
    """One thread per connection, at most ``max_clients`` of them: the one beyond gets 503 at once."""

    daemon_threads = True
    request_queue_size = 128        # a burst of connections is accepted (and refused) rather than SYN-retried

    def __init__(self, addr: tuple[str, int], handler: type, max_clients: int) -> None:
        self.max_clients = max_clients
        self.active = 0
        self.refused = 0
        self.errors = 0
        self._alock = threading.Lock()
        super().__init__(addr, handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._alock:
            full = self.active >= self.max_clients
            if full:
                self.refused += 1
            else:
                self.active += 1
        if full:
            body = b"too many clients; try again later\n"
            try:
                request.settimeout(1.0)
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
                                b"Retry-After: 5\r\nConnection: close\r\nContent-Length: "
                                + str(len(body)).encode() + b"\r\n\r\n" + body)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except Exception:           # no thread could be started: the slot is free again
            self._release()
            self.shutdown_request(request)
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release()

    def _release(self) -> None:
        with self._alock:
            self.active -= 1

    def handle_error(self, request: Any, client_address: Any) -> None:
        with self._alock:
            self.errors += 1
        log.exception("dashboard: request from %s failed", client_address[0] if client_address else "?")


class DashboardServer:
    """Serve ``board`` (live: frames taken every ``period_s``) or a recorded timeline (``frames``).

    Parameters
    ----------
    board : Board
    host, port : str, int
        Where to listen (port 0: a free one; :attr:`url` tells which).
    frames : list of dict, optional
        A replay's timeline (frames with grids): no ticker, the page gets them all.
    period_s : float
        Live: seconds between frames pushed to the pages.
    info : dict, optional
        Shown by the page (e.g. the run folder).
    token : str, optional
        The access token (default: a fresh random one).
    max_clients : int
        Connections served at once (a page holds one or two); beyond, ``503``.
    timeout_s : float
        Socket timeout of every connection (reading a request, writing a response or the stream).
    """

    def __init__(self, board: Board, host: str = "127.0.0.1", port: int = 0, frames: list[dict] | None = None,
                 period_s: float = 0.5, info: dict[str, Any] | None = None, token: str | None = None,
                 max_clients: int = MAX_CLIENTS, timeout_s: float = TIMEOUT_S) -> None:
        self.board = board
        self.replay = frames
        self.period_s = period_s
        self.info = dict(info or {})
        self.token = token or secrets.token_urlsafe(18)
        self.latest: dict[str, Any] | None = None
        self.seq = 0
        self.cond = threading.Condition()
        self.running = False
        self.clients = 0
        self.sent = 0
        self.tick_errors = 0
        handler = type("Handler", (_Handler,), {"dash": self, "timeout": timeout_s})
        self.httpd = _Server((host, port), handler, max_clients)
        self.host, self.port = self.httpd.server_address[:2]
        self._threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in str(self.host) else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def start(self) -> DashboardServer:
        self.running = True
        t = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                             name="dashboard-http", daemon=True)
        t.start()
        self._threads.append(t)
        if self.replay is None:
            t = threading.Thread(target=self._tick, name="dashboard-tick", daemon=True)
            t.start()
            self._threads.append(t)
        # never the token: the run's log is no secret (the URL with it is printed on stdout)
        log.info("dashboard on %s (open the URL with its token, printed on stdout)", self.url.split("?")[0])
        return self

    def healthy(self) -> bool:
        """False once a thread of the running server has ended (the CLI then exits non-zero)."""
        return not self.running or all(t.is_alive() for t in self._threads)

    def stats(self) -> dict[str, int]:
        return {"clients": self.clients, "active": self.httpd.active, "refused": self.httpd.refused,
                "errors": self.httpd.errors, "tick_errors": self.tick_errors, "sent": self.sent}

    def _tick(self) -> None:
        # one frame per period for every page (never one per record: a 10,000-agent fleet sends
        # 10,000 frames/s of telemetry, the pages get two messages/s)
        nxt = time.monotonic()
        while self.running:
            nxt += self.period_s
            try:
                fr = self.board.tick()
            except Exception:   # a bad record must not stop the pages' clock
                self.tick_errors += 1
                log.exception("dashboard frame failed (%d so far)", self.tick_errors)
                fr = None
            if fr is not None:
                with self.cond:
                    self.latest = fr
                    self.seq += 1
                    self.cond.notify_all()
            time.sleep(max(0.0, nxt - time.monotonic()))

    def stop(self) -> None:
        self.running = False
        with self.cond:
            self.cond.notify_all()
        self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def authorised(self, query: dict[str, list[str]], cookie_header: str | None) -> bool:
        given = (query.get("token") or [None])[0]
        if given is None and cookie_header:
            c = SimpleCookie()
            try:
                c.load(cookie_header)
            except Exception:
                return False
            given = c[COOKIE].value if COOKIE in c else None
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())


def dumps(obj: Any) -> str:
    """Compact JSON for the page; a number that is not finite becomes null (JSON has no NaN)."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False)


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


class _Handler(BaseHTTPRequestHandler):
    dash: DashboardServer
    protocol_version = "HTTP/1.1"
    server_version = "tclfleet-dashboard"

    def log_message(self, fmt: str, *args: Any) -> None:   # to logging, not stderr; never the token
        log.debug("%s %s", self.address_string(), redact(fmt % args))

    def _send(self, status: int, body: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        # the page loads only what this server serves (no CDN, nothing from outside)
        self.send_header("Content-Security-Policy", "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj: Any) -> None:
        self._send(HTTPStatus.OK, dumps(obj).encode(), "application/json")

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        q = parse_qs(url.query)
        d = self.dash
        if url.path == "/healthz":
            return self._send(HTTPStatus.OK, b"ok\n", "text/plain")
        if not d.authorised(q, self.headers.get("Cookie")):
            return self._send(HTTPStatus.FORBIDDEN, b"forbidden: open the URL with its token\n", "text/plain")
        if url.path in ("/", "/index.html"):
            body = (STATIC / "index.html").read_bytes()
            cookie = f"{COOKIE}={d.token}; Path=/; HttpOnly; SameSite=Strict"
            return self._send(HTTPStatus.OK, body, "text/html; charset=utf-8", {"Set-Cookie": cookie})
        if url.path.startswith("/static/"):
            return self._static(url.path[len("/static/"):])
        if url.path == "/api/meta":
            return self._json({**d.board.meta(), "mode": "replay" if d.replay is not None else "live",
                               "period_s": d.period_s, "info": d.info})
        if url.path == "/api/history":
            if d.replay is not None:
                return self._json({"frames": d.replay, "events": d.board.events_since(-1)})
            with d.board.lock:
                frames = list(d.board.frames)
            return self._json({"frames": frames, "events": d.board.events_since(-1)})
        if url.path == "/api/stream":
            return self._stream(q)
        self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")

    def _static(self, rel: str) -> None:
        path = (STATIC / rel).resolve()
        if STATIC.resolve() not in path.parents or not path.is_file():
            return self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        self._send(HTTPStatus.OK, path.read_bytes(), ctype)

    def _stream(self, q: dict[str, list[str]]) -> None:
        d = self.dash
        try:
            after = int((q.get("after") or [self.headers.get("Last-Event-ID") or "-1"])[0])
        except ValueError:
            after = -1
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        d.clients += 1
        seen = -1
        try:
            self.wfile.write(b"retry: 1000\n\n")
            self.wfile.flush()
            while d.running:
                with d.cond:
                    if d.seq == seen:
                        d.cond.wait(timeout=5.0)
                    fr, seq = d.latest, d.seq
                events = d.board.events_since(after)
                if events:
                    after = events[-1]["id"]
                if fr is None or seq == seen:
                    if d.replay is not None or fr is None:
                        self.wfile.write(b": keep-alive\n\n")
                        self.wfile.flush()
                    if d.replay is not None:
                        time.sleep(5.0)
                    continue
                seen = seq
                msg = dumps({"frame": fr, "events": events})
                self.wfile.write(f"id: {after}\nevent: frame\ndata: {msg}\n\n".encode())
                self.wfile.flush()
                d.sent += 1
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass   # the page went away
        finally:
            d.clients -= 1
