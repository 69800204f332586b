"""The live view's web server (aiohttp): the page, one WebSocket per browser, run files, control.

Security (docs in README "Live view"):

* binds ``127.0.0.1`` unless told otherwise; any other address logs and prints a warning
  (put the page behind a reverse proxy instead, or name the address and accept the warning);
* a random token (``secrets.token_urlsafe``) in the URL, as Jupyter does: every route but the
  page's own code under ``/static/`` answers 403 without it; compared in constant time;
* a request whose ``Origin`` is not this server (or one named with ``allow_origins``) gets 403,
  WebSocket upgrades included (cross-site WebSocket hijacking);
* read-only unless ``control``: then ``POST /api/control/{start,stop,abort}`` also needs the
  page's CSRF token in the ``X-CSRF-Token`` header (a second random value, only in the page
  served with the right token), a JSON content type and an allowed ``Origin``.

Routes: ``/`` the page, ``/static/NAME`` its code, ``/ws`` the WebSocket, ``/api/stats``,
``/api/runs`` (the daemon's ``runs.list``), ``/api/runs/RUN`` (``runs.get``, the files present,
results/summary.json), ``/runs/RUN/files/NAME`` (the run files of :data:`RESULT_FILES` and
:data:`RUN_FILES`), ``/runs/RUN/export.h5`` (the run as ``fsitrack export RUN`` writes it, made
on request), ``POST /api/control/{start,stop,abort}`` (``--control`` only).

Fan-out: :class:`Hub` holds one bounded queue per browser (``deque(maxlen=queue_len)``): a
browser that cannot keep up loses its oldest messages (counted in ``/api/stats``), never
slows the feed or the daemon.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import os
import secrets
import shutil
import sys
import tempfile
import time
from collections import deque
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from fsitrack.daemon.client import Client, DaemonNotRunning, RpcError

from .feed import REPLAY_ORDER, RESULT_FILES, RUN_FILES, DaemonFeed, Message, read_doc, run_files

log = logging.getLogger(__name__)

CONTROL_ACTIONS = {"start": "run.start", "stop": "run.stop", "abort": "run.abort"}
STATIC_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".svg": "image/svg+xml"}


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ClientQueue:
    """One browser's bounded queue: a full queue drops its oldest message."""

    def __init__(self, maxlen: int) -> None:
        self.q: deque[Message] = deque(maxlen=maxlen)
        self.ready = asyncio.Event()
        self.dropped = 0
        self.sent = 0

    def put(self, m: Message) -> None:
        if len(self.q) == self.q.maxlen:
            self.dropped += 1
        self.q.append(m)
        self.ready.set()


class Hub:
    """Every browser's queue, and the newest message of each replay slot (for a new browser)."""

    def __init__(self, queue_len: int = 256) -> None:
        self.queue_len = queue_len
        self.clients: set[ClientQueue] = set()
        self.slots: dict[str, Message] = {}
        self.published = 0
        self.dropped_gone = 0  # drops of browsers that have left
        self.loop: asyncio.AbstractEventLoop | None = None

    def publish_threadsafe(self, m: Message) -> None:
        loop = self.loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self.publish, m)

    def publish(self, m: Message) -> None:
        empty = m.text is None and m.binary is None
        if m.slot is not None:
            if empty:
                self.slots.pop(m.slot, None)
            else:
                self.slots[m.slot] = m
        if empty or not m.live:
            return
        self.published += 1
        for c in self.clients:
            c.put(m)

    def join(self) -> ClientQueue:
        c = ClientQueue(self.queue_len)
        for slot in REPLAY_ORDER:
            m = self.slots.get(slot)
            if m is not None:
                c.put(m)
        self.clients.add(c)
        return c

    def leave(self, c: ClientQueue) -> None:
        self.clients.discard(c)
        self.dropped_gone += c.dropped

    def stats(self) -> dict:
        return {"clients": len(self.clients), "published": self.published,
                "dropped": self.dropped_gone + sum(c.dropped for c in self.clients),
                "per_client": [{"sent": c.sent, "dropped": c.dropped, "queued": len(c.q)}
                               for c in self.clients]}


class ViewServer:
    """The view over the daemon on ``socket_path``; ``await start()``, then :attr:`url`."""

    def __init__(self, socket_path: str, *, host: str = "127.0.0.1", port: int = 8765,
                 token: str | None = None, control: bool = False, allow_origins: tuple[str, ...] = (),
                 queue_len: int = 256, retry_s: float = 0.5) -> None:
        self.socket_path = str(socket_path)
        self.host, self.port = host, port
        self.token = token or secrets.token_urlsafe(24)
        self.csrf = secrets.token_urlsafe(24)
        self.control = control
        self.allow_origins = tuple(o.rstrip("/") for o in allow_origins)
        self.hub = Hub(queue_len)
        self.feed = DaemonFeed(self.socket_path, self.hub.publish_threadsafe, retry_s=retry_s)
        self._runner: web.AppRunner | None = None
        self._sockets: set[web.WebSocketResponse] = set()
        self.started = time.time()

    # ------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def warnings(self) -> list[str]:
        if is_loopback(self.host):
            return []
        return [f"fsitrack view: listening on {self.host}, not loopback: anyone who can reach this "
                "address and has the token sees the runs" + (" and can start and stop them" if self.control
                                                              else "") +
                "; put the page behind a reverse proxy (README 'Live view') or bind 127.0.0.1"]

    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard], client_max_size=64 * 1024)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/stats", self._stats)
        app.router.add_get("/api/runs", self._runs)
        app.router.add_get("/api/runs/{run_id}", self._run)
        app.router.add_get("/runs/{run_id}/files/{name:.+}", self._file)
        app.router.add_get("/runs/{run_id}/export.h5", self._export)
        app.router.add_post("/api/control/{action}", self._control_call)
        return app

    async def start(self) -> str:
        self.hub.loop = asyncio.get_running_loop()
        for w in self.warnings():
            log.warning(w)
            print(w, file=sys.stderr)
        self._runner = web.AppRunner(self.app(), access_log=None, handle_signals=False, shutdown_timeout=2.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
        await site.start()
        if self.port == 0:
            self.port = site._server.sockets[0].getsockname()[1]  # type: ignore[union-attr]
        self.feed.start()
        return self.url

    async def close(self) -> None:
        await asyncio.get_running_loop().run_in_executor(None, self.feed.stop)
        for ws in list(self._sockets):  # the browsers reconnect by themselves, to the next server
            await ws.close(code=1001, message=b"view server stopping")
        if self._runner is not None:
            await self._runner.cleanup()

    # ------------------------------------------------------------ guards
    def _allowed_origin(self, origin: str) -> bool:
        if origin.rstrip("/") in self.allow_origins:
            return True
        u = urlsplit(origin)
        if u.scheme not in ("http", "https") or u.port != self.port:
            return False
        return u.hostname in {self.host, "127.0.0.1", "localhost", "::1"}

    def _token_ok(self, request: web.Request) -> bool:
        given = request.query.get("token") or ""
        auth = request.headers.get("Authorization", "")
        if not given and auth.startswith("token "):
            given = auth[6:]
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        origin = request.headers.get("Origin")
        if origin is not None and not self._allowed_origin(origin):
            return _refuse(403, f"cross-origin request from {origin} refused")
        if not request.path.startswith("/static/") and not self._token_ok(request):
            why = "wrong token" if (request.query.get("token") or request.headers.get("Authorization")) \
                else "no token"
            return _refuse(403, f"{why}: open the URL `fsitrack view` printed (it ends in ?token=...)")
        resp = await handler(request)
        if isinstance(resp, web.Response) and not isinstance(resp, web.WebSocketResponse):
            resp.headers.setdefault("X-Content-Type-Options", "nosniff")
            resp.headers.setdefault("Referrer-Policy", "no-referrer")  # the token is in the URL
            resp.headers.setdefault("Cache-Control", "no-store")
        return resp

    # ------------------------------------------------------------ routes
    async def _index(self, request: web.Request) -> web.Response:
        html = _static_text("index.html")
        html = html.replace("{{CSRF}}", self.csrf if self.control else "").replace(
            "{{CONTROL}}", "true" if self.control else "false")
        resp = web.Response(text=html, content_type="text/html")
        resp.headers["Content-Security-Policy"] = (
            "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
            "connect-src 'self' ws: wss:; frame-ancestors 'none'")
        return resp

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        suffix = Path(name).suffix
        if "/" in name or name.startswith(".") or suffix not in STATIC_TYPES:
            raise web.HTTPNotFound()
        try:
            text = _static_text(name)
        except FileNotFoundError:
            raise web.HTTPNotFound() from None
        return web.Response(text=text, content_type=STATIC_TYPES[suffix])

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=4096)
        await ws.prepare(request)
        self._sockets.add(ws)
        q = self.hub.join()
        await ws.send_str(json.dumps({"type": "hello", "control": self.control, "t": time.time(),
                                      "socket": self.socket_path}))

        async def reader() -> None:  # the browser says nothing we need; this sees it leave
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:
                    break

        rt = asyncio.create_task(reader())
        try:
            while not ws.closed and not rt.done():
                waiter = asyncio.create_task(q.ready.wait())
                await asyncio.wait({waiter, rt}, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                q.ready.clear()
                while q.q and not ws.closed:
                    m = q.q.popleft()
                    if m.binary is not None:
                        await ws.send_bytes(m.binary)
                    else:
                        await ws.send_str(m.text or "")
                    q.sent += 1
        except (ConnectionResetError, RuntimeError):
            pass
        finally:
            self.hub.leave(q)
            self._sockets.discard(ws)
            rt.cancel()
            await ws.close()
        return ws

    async def _stats(self, request: web.Request) -> web.Response:
        return web.json_response({"hub": self.hub.stats(), "feed": {"up": self.feed.up,
                                  "error": self.feed.last_error, **self.feed.stats},
                                  "control": self.control, "started": self.started})

    async def _daemon(self, method: str, **params: Any) -> Any:
        def call() -> Any:
            with Client(self.socket_path, timeout=30.0) as c:
                return c.call(method, **params)
        try:
            return await asyncio.get_running_loop().run_in_executor(None, call)
        except DaemonNotRunning as e:
            raise web.HTTPServiceUnavailable(text=str(e)) from None
        except RpcError as e:
            raise web.HTTPBadRequest(text=json.dumps({"code": e.code, "message": str(e.message),
                                                      "data": e.data}, default=str),
                                     content_type="application/json") from None

    async def _runs(self, request: web.Request) -> web.Response:
        runs = await self._daemon("runs.list")
        return web.json_response(runs, dumps=_dumps)

    async def _run(self, request: web.Request) -> web.Response:
        info = await self._daemon("runs.get", run_id=request.match_info["run_id"])
        missing: list[str] = []
        summary = read_doc(Path(info.get("path") or "") / "results" / "summary.json", missing)
        return web.json_response({"info": info, **run_files(info), "summary": summary,
                                  "missing": missing, "calibration": self.feed.calibration}, dumps=_dumps)

    async def _file(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        allowed = {f"results/{n}" for n in RESULT_FILES} | set(RUN_FILES)
        if name not in allowed:
            raise web.HTTPNotFound(text=f"{name}: not a run file the view serves ({sorted(allowed)})")
        info = await self._daemon("runs.get", run_id=request.match_info["run_id"])
        p = Path(info["path"]) / name
        if not p.is_file():
            raise web.HTTPNotFound(text=f"{name}: not in run {info.get('run_id')}")
        resp = web.FileResponse(p)
        if p.suffix in (".npy", ".csv", ".jsonl"):
            resp.headers["Content-Disposition"] = f'attachment; filename="{p.name}"'
        return resp

    async def _export(self, request: web.Request) -> web.StreamResponse:
        """The run as one HDF5 file, made by :func:`fsitrack.io.export.export_hdf5` (what
        ``fsitrack export RUN`` writes) into a temporary file, unlinked once open and streamed:
        nothing is written into the run directory, nothing is left behind."""
        from fsitrack.errors import CorruptRunError, FsitrackError, NotFound
        from fsitrack.io.export import export_hdf5

        info = await self._daemon("runs.get", run_id=request.match_info["run_id"])
        run_id = info["run_id"]
        tmp = Path(tempfile.mkdtemp(prefix="fsitrack-view-export-"))
        out = tmp / f"{run_id}.h5"
        try:
            try:
                await asyncio.get_running_loop().run_in_executor(None, export_hdf5, info["path"], out, run_id)
            except NotFound as e:
                raise web.HTTPNotFound(text=f"export {run_id}: {e}") from None
            except CorruptRunError as e:
                raise web.HTTPConflict(text=f"export {run_id}: {e}") from None
            except (FsitrackError, OSError) as e:  # the view's temporary directory: full, read-only
                raise web.HTTPServiceUnavailable(text=f"export {run_id}: {type(e).__name__}: {e}") from None
            f = open(out, "rb")  # closed below, after streaming
        finally:
            shutil.rmtree(tmp, ignore_errors=True)  # the open file stays readable until closed
        with f:
            size = os.fstat(f.fileno()).st_size
            resp = web.StreamResponse(headers={
                "Content-Type": "application/x-hdf5", "Content-Length": str(size),
                "Content-Disposition": f'attachment; filename="{run_id}.h5"',
                "X-Content-Type-Options": "nosniff", "Cache-Control": "no-store"})
            await resp.prepare(request)
            while chunk := f.read(1 << 20):
                await resp.write(chunk)
            await resp.write_eof()
        return resp

    async def _control_call(self, request: web.Request) -> web.Response:
        action = request.match_info["action"]
        if not self.control:
            return _refuse(403, "read-only view: start it with `fsitrack view --control` "
                                "for start, stop and abort")
        if action not in CONTROL_ACTIONS:
            raise web.HTTPNotFound(text=f"control action {action!r} is not one of {sorted(CONTROL_ACTIONS)}")
        if request.headers.get("Origin") is None:
            return _refuse(403, "control call without an Origin header refused")
        given = request.headers.get("X-CSRF-Token", "")
        if not given or not hmac.compare_digest(given.encode(), self.csrf.encode()):
            return _refuse(403, "control call without the page's CSRF token refused")
        if request.content_type != "application/json":
            return _refuse(415, "control calls are application/json")
        try:
            body = await request.json()
        except ValueError:
            return _refuse(400, "control call body is not JSON")
        params = body if isinstance(body, dict) and action == "start" else {}
        result = await self._daemon(CONTROL_ACTIONS[action], **params)
        return web.json_response({"ok": True, "result": result}, dumps=_dumps)


def _dumps(o: Any) -> str:
    return json.dumps(o, default=str)


def _refuse(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


def _static_text(name: str) -> str:
    return resources.files("fsitrack.view").joinpath("static", name).read_text(encoding="utf-8")


async def serve(server: ViewServer, ready=None) -> None:
    """Serve until cancelled; ``ready(url)`` once listening."""
    url = await server.start()
    if ready is not None:
        ready(url)
    try:
        await asyncio.Event().wait()
    finally:
        await server.close()
