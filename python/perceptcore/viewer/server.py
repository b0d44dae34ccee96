"""The viewer's HTTP server (the standard library's, one thread per request).

It answers only its own routes: the page, its four assets (shipped in the package, no CDN) and
a JSON API. No part of a request's path reaches the file system: a path is looked up as a
whole in the route table, so ``..``, ``%2e%2e`` and absolute paths are simply unknown routes
(404). A request that fails answers 4xx or 500 with a JSON error; the server keeps serving.

API (states in degrees; answers are JSON, pictures in them PNG or JPEG data URLs):

- ``GET /api/info``: what the target is (model page: joints and their ranges, k, whether it has
  a test split; tracking page: the estimates, their std and the truth over time).
- ``GET /api/render?x=D1,D2,...[&test=I]``: the prediction at a state, clamped to the ranges,
  with its references, flows, blend weights and occlusion map; with ``test``, that test frame's
  true image and the error. ``server_ms`` is the server's time for it.
- ``GET /api/test``: a random test frame's index and state.
- ``GET /api/frame?i=I``: a tracking run's frame I: footage, prediction at the estimate, residual.
"""

from __future__ import annotations

import dataclasses
import errno
import http.server
import json
import os
import socket
import sys
import time
from dataclasses import dataclass
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from ..settings import OnDevice, check_within, setting
from .targets import ModelTarget, TrackTarget, open_target

ASSETS = {
    "/viewer.css": ("viewer.css", "text/css; charset=utf-8"),
    "/common.js": ("common.js", "text/javascript; charset=utf-8"),
    "/model.js": ("model.js", "text/javascript; charset=utf-8"),
    "/track.js": ("track.js", "text/javascript; charset=utf-8"),
}
PAGES = {"model": "model.html", "track": "track.html"}


def _asset(name: str) -> bytes:
    return resources.files("perceptcore.viewer").joinpath("static", name).read_bytes()


class BadRequest(ValueError):
    """A request the target cannot answer (a missing or malformed parameter): 400."""


def _numbers(query: dict, key: str) -> list[float]:
    if key not in query:
        raise BadRequest(f"missing parameter {key}")
    try:
        return [float(v) for v in query[key][0].split(",")]
    except ValueError:
        raise BadRequest(f"{key} must be comma-separated numbers") from None


def _camera(query: dict) -> str | None:
    return query["camera"][0] if "camera" in query else None


def _integer(query: dict, key: str) -> int | None:
    if key not in query:
        return None
    try:
        return int(query[key][0])
    except ValueError:
        raise BadRequest(f"{key} must be an integer") from None


class ViewerServer(http.server.ThreadingHTTPServer):
    """Listens on ``host``:``port`` (0: any free port; :attr:`url` says which) from the start,
    so that a port in use fails before any work; :meth:`show` gives it its target."""

    daemon_threads = True

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, verbose: bool = False) -> None:
        self.target, self.verbose = None, verbose
        self.assets = {route: (_asset(name), kind) for route, (name, kind) in ASSETS.items()}
        try:
            super().__init__((host, port), ViewerHandler)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise OSError(f"port {port} on {host} is in use; pick another with --port") from None
            if isinstance(err, socket.gaierror) or err.errno == errno.EADDRNOTAVAIL:
                raise OSError(f"cannot listen on host {host!r} ({err.strerror or err})") from None
            raise

    def show(self, target: ModelTarget | TrackTarget) -> None:
        if isinstance(target, ModelTarget):
            target.warm_up()
        self.target = target
        self.page = _asset(PAGES[target.kind])
        self.info = json.dumps(target.info()).encode()

    def run(self, browser: bool = True) -> None:
        """Serves until Ctrl-C, after printing the URL (and opening it in the browser)."""
        print(f"perceptcore view: {self.target.description} at {self.url} (Ctrl-C stops)", flush=True)
        if browser:
            import webbrowser

            webbrowser.open(self.url)
        try:
            self.serve_forever()
        except KeyboardInterrupt:
            print("perceptcore view: stopped", file=sys.stderr)

    def server_close(self) -> None:
        super().server_close()
        if isinstance(self.target, TrackTarget):
            self.target.close()

    def handle_error(self, request, client_address) -> None:
        """A client that went away mid-answer (a tab closed) is no error; others are logged."""
        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"

    def answer(self, path: str, query: dict) -> tuple[int, bytes, str]:
        """(status, body, content type) for a GET of ``path``."""
        if self.target is None:
            return 503, json.dumps({"error": "still loading"}).encode(), "application/json"
        if path == "/":
            return 200, self.page, "text/html; charset=utf-8"
        if path in self.assets:
            body, kind = self.assets[path]
            return 200, body, kind
        target = self.target
        if path == "/api/info":
            return 200, self.info, "application/json"
        if path == "/api/render" and isinstance(target, ModelTarget):
            answer = target.at(_camera(query)).render(_numbers(query, "x"), _integer(query, "test"))
        elif path == "/api/test" and isinstance(target, ModelTarget):
            answer = target.at(_camera(query)).test_state()
        elif path == "/api/frame" and isinstance(target, TrackTarget):
            index = _integer(query, "i")
            if index is None:
                raise BadRequest("missing parameter i")
            answer = target.frame(index, _camera(query))
        else:
            return 404, json.dumps({"error": "no such page"}).encode(), "application/json"
        return 200, json.dumps(answer).encode(), "application/json"


class ViewerHandler(http.server.BaseHTTPRequestHandler):
    server: ViewerServer
    server_version = "perceptcore-view"
    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:  # noqa: N802 (the standard library's name)
        started = time.perf_counter()
        try:
            url = urlsplit(self.path)
            status, body, kind = self.server.answer(url.path, parse_qs(url.query))
        except (BadRequest, ValueError) as err:
            status, body, kind = 400, json.dumps({"error": str(err)}).encode(), "application/json"
        except Exception as err:  # a request never takes the server down
            status, body, kind = 500, json.dumps({"error": f"{type(err).__name__}: {err}"}).encode(), "application/json"
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("Server-Timing", f"total;dur={1000 * (time.perf_counter() - started):.1f}")
        self.end_headers()
        self.wfile.write(body)

    def do_HEAD(self) -> None:  # noqa: N802
        self.send_error(405)

    def do_POST(self) -> None:  # noqa: N802
        self.send_error(405)

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (the standard library's name)
        if self.server.verbose:
            sys.stderr.write(f"view: {self.address_string()} {format % args}\n")


@dataclass(frozen=True)
class ViewSettings(OnDevice):
    """What ``perceptcore view`` shows and where it listens."""

    footage: str | None = setting(None, "with a model file: track this footage and show the run", metavar="SOURCE")
    robust: bool = setting(False, "track the footage as track --robust does and show the pixel weights")
    data: str | None = setting(
        None, "the store to draw test states from (default: the model's own)", metavar="STORE.h5"
    )
    port: int = setting(8765, "0: any free port")
    host: str = setting("127.0.0.1", "the address to listen on (127.0.0.1: this computer only)")
    browser: bool = setting(True, "open the page in a browser (--no-browser: print the URL only)")
    verbose: bool = setting(False, "log each request to stderr")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_within(self, "port", 0, 65535)


def view(path: str | os.PathLike, settings: ViewSettings | None = None, **fields) -> None:
    """Serves what ``path`` holds (see :func:`open_target`) until Ctrl-C, printing the URL.

    Args:
        path: a model file, a forward-model run folder or a ``track`` output folder.
        settings: the footage, address and device; ``fields`` (``port=0``) set or override them.
    """
    s = dataclasses.replace(settings, **fields) if settings else ViewSettings(**fields)
    server = ViewerServer(s.host, s.port, s.verbose)  # a port in use fails before any work
    try:
        target = open_target(path, footage=s.footage, data=s.data, device=s.device, robust=s.robust)
        server.show(target)
        server.run(browser=s.browser)
    finally:
        server.server_close()
