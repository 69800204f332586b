"""Serial transport for the Zaber ASCII protocol.

One :class:`Transport` owns one pyserial port behind one lock.  Each
:meth:`Transport.request` sends a command tagged with a message id (0-99,
cycling), then reads until the reply with that id arrives or the deadline
passes.  Alerts seen on the way are queued (:meth:`alerts`), info lines are
kept (:meth:`infos`), garbage lines are logged and skipped, and replies with
another id (late answers to an earlier, timed-out request) are dropped.

Timeouts here are host (wall) time: they bound I/O, not the bench's motion.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import serial

from .errors import ChecksumMismatch, StageLost, StageTimeout
from .protocol import Alert, Garbage, Info, Parser, Reply, Role, encode_command

__all__ = ["Transport"]

log = logging.getLogger(__name__)

#: Zaber ASCII default link settings (X-Series: 115200 8-N-1, no flow control).
SERIAL_SETTINGS: dict[str, Any] = {"baudrate": 115200, "bytesize": 8, "parity": "N", "stopbits": 1}

_READ_SLICE_S = 0.02  # pyserial read timeout; the request deadline is checked between slices


class Transport:
    """Request/reply over one serial port.  Thread-safe: one lock per port."""

    def __init__(
        self,
        url: str,
        *,
        device: int = 1,
        timeout_s: float = 1.0,
        use_checksum: bool = True,
        serial_factory: Callable[..., Any] = serial.serial_for_url,
        alert_queue_len: int = 256,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError("timeout_s must be > 0")
        self.url = url
        self.device = device
        self.timeout_s = timeout_s
        self.use_checksum = use_checksum
        self._factory = serial_factory
        self._lock = threading.Lock()
        self._port: Any = None
        self._parser = Parser(Role.HOST)
        self._next_id = 0
        self._alerts: collections.deque[Alert] = collections.deque(maxlen=alert_queue_len)
        self._infos: collections.deque[Info] = collections.deque(maxlen=alert_queue_len)
        self._lost: str | None = None
        self.garbage_count = 0
        self.clock = clock  # stamps StageTimeout.asked_at (the read deadline is host time)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        with self._lock:
            if self._port is not None:
                return
            try:
                self._port = self._factory(self.url, timeout=_READ_SLICE_S, **SERIAL_SETTINGS)
            except (serial.SerialException, OSError) as exc:
                raise StageLost(f"cannot open {self.url}: {exc}") from exc
            self._lost = None
            self._parser = Parser(Role.HOST)
            try:
                self._port.reset_input_buffer()
            except (serial.SerialException, OSError) as exc:
                self._mark_lost(exc)

    def close(self) -> None:
        with self._lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError) as exc:  # already gone
                log.debug("closing %s: %s", self.url, exc)

    @property
    def is_open(self) -> bool:
        return self._port is not None and self._lost is None

    def __enter__(self) -> Transport:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ requests
    def request(self, text: str, *, axis: int = 1, timeout_s: float | None = None) -> Reply:
        """Send ``text`` to ``axis`` (0 = whole device) and return its reply.

        Raises :class:`StageTimeout` when no reply with the sent id arrives in
        time, :class:`StageLost` when the port fails, and
        :class:`ChecksumMismatch` when the reply to this id arrives corrupted.
        The caller interprets ``OK``/``RJ`` and flags.
        """
        timeout = self.timeout_s if timeout_s is None else timeout_s
        asked_at = self.clock()  # before the lock: another thread's request may hold the port
        with self._lock:
            port = self._ensure_port()
            message_id = self._next_id
            self._next_id = (self._next_id + 1) % 100
            wire = encode_command(
                text, device=self.device, axis=axis, message_id=message_id,
                use_checksum=self.use_checksum,
            )
            log.debug("-> %r", wire)
            try:
                port.write(wire)
                port.flush()
            except (serial.SerialException, OSError) as exc:
                self._mark_lost(exc)
            deadline = time.monotonic() + timeout
            while True:
                for event in self._read_events(port):
                    reply = self._dispatch(event, message_id, text)
                    if reply is not None:
                        return reply
                if time.monotonic() >= deadline:
                    raise StageTimeout(
                        f"no reply to {text!r} (id {message_id}) within {timeout:g} s on {self.url}",
                        asked_at=asked_at,
                    )

    def poll(self) -> None:
        """Read whatever is waiting (alerts, stray lines) without sending."""
        with self._lock:
            port = self._ensure_port()
            for event in self._read_events(port, block=False):
                self._dispatch(event, None, "")

    def alerts(self) -> list[Alert]:
        """Drain the queued alerts (oldest first)."""
        with self._lock:
            out = list(self._alerts)
            self._alerts.clear()
        return out

    def infos(self) -> list[Info]:
        with self._lock:
            out = list(self._infos)
            self._infos.clear()
        return out

    # ------------------------------------------------------------------ internals
    def _ensure_port(self) -> Any:
        if self._lost is not None:
            raise StageLost(f"{self.url} was lost: {self._lost}")
        if self._port is None:
            raise StageLost(f"{self.url} is not open")
        return self._port

    def _mark_lost(self, exc: BaseException) -> None:
        self._lost = str(exc) or type(exc).__name__
        raise StageLost(f"{self.url} vanished: {self._lost}") from exc

    def _read_events(self, port: Any, *, block: bool = True) -> list[Any]:
        try:
            waiting = port.in_waiting
            if waiting or block:
                data = port.read(max(1, waiting))
            else:
                data = b""
        except (serial.SerialException, OSError) as exc:
            self._mark_lost(exc)
        if not data:
            return []
        log.debug("<- %r", data)
        return self._parser.feed(data)

    def _dispatch(self, event: Any, message_id: int | None, text: str) -> Reply | None:
        if isinstance(event, Reply):
            if message_id is not None and event.message_id == message_id:
                return event
            log.warning("dropping reply with id %s (waiting for %s): %s",
                        event.message_id, message_id, event)
        elif isinstance(event, Alert):
            self._alerts.append(event)
        elif isinstance(event, Info):
            self._infos.append(event)
        elif isinstance(event, Garbage):
            self.garbage_count += 1
            log.warning("skipping garbage line from %s: %r (%s)",
                        self.url, event.line, event.reason)
            if message_id is not None and event.message_id == message_id:
                raise ChecksumMismatch(
                    f"reply to {text!r} (id {message_id}) failed its checksum: {event.reason}",
                    line=event.line,
                )
        return None
