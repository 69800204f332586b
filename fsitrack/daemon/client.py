"""Synchronous client for the daemon's JSON-RPC socket (what the CLI uses).

    with Client() as c:
        c.call("status")
        for event in c.subscribe():        # blocks; ends when the daemon closes the connection
            print(event)

``call`` raises ``RpcError(code, message, data)`` for an error response, ``TimeoutError``
when no answer comes within ``timeout`` seconds, ``ConnectionError`` when the daemon
closes the connection.  Notifications that arrive while ``call`` waits are kept for
``subscribe``/``events``.
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

from fsitrack.daemon.protocol import DEFAULT_SOCKET_PATH, NOTIFICATION_METHOD, RpcError
from fsitrack.errors import AccessDenied, DaemonNotRunning

__all__ = ["Client", "DaemonNotRunning", "RpcError"]

START_HINT = ("start it with `sudo systemctl start fsitrack` "
              "(or run `fsitrack daemon --config FILE` in a terminal)")


def _group_of(path: str) -> str:
    """The name of the group owning ``path`` (the socket's: the service's group), or its
    directory's when the socket itself cannot be seen."""
    import grp

    for p in (path, os.path.dirname(path)):
        try:
            gid = os.stat(p).st_gid
            break
        except OSError:
            continue
    else:
        return "fsitrack"
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


class Client:
    def __init__(self, socket_path: str | os.PathLike[str] = DEFAULT_SOCKET_PATH,
                 timeout: float | None = 10.0) -> None:
        self.socket_path = os.fspath(socket_path)
        self.timeout = timeout
        self._ids = itertools.count(1)
        self._buf = bytearray()
        self._events: deque[dict[str, Any]] = deque()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            self._sock.settimeout(timeout)
            self._sock.connect(self.socket_path)
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            self._sock.close()
            why = "no socket" if isinstance(exc, FileNotFoundError) else "nobody listening on the socket"
            raise DaemonNotRunning(
                f"the fsitrack daemon is not running ({why} at {self.socket_path}); {START_HINT}") from None
        except PermissionError:
            self._sock.close()
            group = _group_of(self.socket_path)
            raise AccessDenied(
                self.socket_path, "connecting to the daemon",
                f"the daemon's socket is for group '{group}': add yourself with "
                f"`sudo usermod -aG {group} $USER` and log in again") from None
        except BaseException:
            self._sock.close()
            raise

    # -- plumbing
    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, obj: Any) -> None:
        try:
            self._sock.sendall(json.dumps(obj, separators=(",", ":")).encode() + b"\n")
        except (BrokenPipeError, ConnectionResetError):
            # The daemon closed on us (client limit, shutdown): what it said last is still queued.
            deadline = None if self.timeout is None else time.monotonic() + self.timeout
            while True:
                msg = self._read(deadline)      # ConnectionError at EOF
                if isinstance(msg, dict) and msg.get("id") is None and "error" in msg:
                    raise RpcError.from_json(msg["error"]) from None

    def _read(self, deadline: float | None) -> Any:
        """Next message from the daemon; TimeoutError past ``deadline`` (monotonic)."""
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                if line.strip():
                    return json.loads(line)
                continue
            if deadline is None:
                self._sock.settimeout(None)
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no answer from the daemon within {self.timeout} s")
                self._sock.settimeout(left)
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ConnectionError("the daemon closed the connection")
            self._buf += chunk

    def _wait_for(self, id_: int, timeout: float | None) -> Any:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._read(deadline)
            if isinstance(msg, list):      # a batch answer we did not ask for: ignore
                continue
            if not isinstance(msg, dict):
                continue
            if "id" not in msg and msg.get("method") == NOTIFICATION_METHOD:
                self._events.append(msg.get("params") or {})
                continue
            if msg.get("id") == id_:
                if "error" in msg:
                    raise RpcError.from_json(msg["error"])
                return msg.get("result")
            if msg.get("id") is None and "error" in msg:   # connection-level error (limit, shutdown)
                raise RpcError.from_json(msg["error"])

    # -- API
    def call(self, method: str, /, **params: Any) -> Any:
        """Call ``method`` with named ``params``; its result, or RpcError."""
        id_ = next(self._ids)
        req: dict[str, Any] = {"jsonrpc": "2.0", "id": id_, "method": method}
        if params:
            req["params"] = params
        self._send(req)
        return self._wait_for(id_, self.timeout)

    def notify(self, method: str, /, **params: Any) -> None:
        """Send a JSON-RPC notification (no answer)."""
        req: dict[str, Any] = {"jsonrpc": "2.0", "method": method}
        if params:
            req["params"] = params
        self._send(req)

    def subscribe(self, types: list[str] | None = None,
                  timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """Subscribe, then yield each event (the notification's params) until the connection ends.

        ``timeout``: seconds to wait for each event (None: forever); TimeoutError past it.
        """
        self.call("subscribe", **({"types": types} if types else {}))
        return self.events(timeout)

    def events(self, timeout: float | None = None) -> Iterator[dict[str, Any]]:
        while True:
            while self._events:
                yield self._events.popleft()
            deadline = None if timeout is None else time.monotonic() + timeout
            try:
                msg = self._read(deadline)
            except ConnectionError:
                return
            if isinstance(msg, dict) and "id" not in msg and msg.get("method") == NOTIFICATION_METHOD:
                self._events.append(msg.get("params") or {})
            elif isinstance(msg, dict) and msg.get("id") is None and "error" in msg:
                raise RpcError.from_json(msg["error"])

    def unsubscribe(self) -> Any:
        return self.call("unsubscribe")
