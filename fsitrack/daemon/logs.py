"""Logging for the daemon: structlog in front, stdlib ``logging`` underneath.

* TTY: structlog's readable ``ConsoleRenderer``.
* Not a TTY (journald, a pipe, a file): one JSON object per line, prefixed with
  ``<N>``, the syslog priority of the record (``<3>`` error, ``<4>`` warning,
  ``<6>`` info, ``<7>`` debug, ``<2>`` critical).  journald strips the prefix and
  files the line at that priority (``SyslogLevelPrefix=`` is on by default), so
  ``journalctl -p warning -u fsitrack`` works.
* Records from stdlib loggers (pyusb's ``usb``, ``nidaqmx``, ``serial``, ``asyncio``,
  warnings) go through the same ``ProcessorFormatter`` and come out in the same
  format, with the same timestamp and level keys.

pyusb silences its ``usb`` logger when imported (level CRITICAL+10 unless
``$PYUSB_DEBUG`` is set); ``configure_logging`` imports it first and sets that logger
to WARNING, so device warnings from pyusb reach the journal too.

``configure_logging`` is idempotent: it replaces the handler it installed before.
Loggers are not cached (``cache_logger_on_first_use=False``): the daemon logs a few
lines per command, and an uncached logger lets tests capture output.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import IO, Any

import structlog

_HANDLER_FLAG = "_fsitrack_handler"

#: stdlib level -> syslog priority (RFC 5424 severity)
SYSLOG_PRIORITY = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4), (logging.INFO, 6))


def syslog_priority(levelno: int) -> int:
    for threshold, prio in SYSLOG_PRIORITY:
        if levelno >= threshold:
            return prio
    return 7


class JournaldFormatter(structlog.stdlib.ProcessorFormatter):
    """ProcessorFormatter that prefixes every output line with ``<priority>``."""

    def __init__(self, *args: Any, prefix: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.prefix = prefix

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if not self.prefix:
            return text
        tag = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(tag + line for line in text.split("\n"))


def _shared_processors() -> list[Any]:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_logger_name,
        structlog.stdlib.add_log_level,
        structlog.stdlib.PositionalArgumentsFormatter(),
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]


def _unsilence_pyusb() -> None:
    if os.environ.get("PYUSB_DEBUG"):
        return                      # the user asked pyusb for its own tracing setup
    try:
        import usb  # noqa: F401  (its import sets the level we undo)
    except ImportError:
        return
    usb_log = logging.getLogger("usb")
    if usb_log.level > logging.CRITICAL:
        usb_log.setLevel(logging.WARNING)


class _CurrentStderr(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when a record is written (the default
    stream): one configured while stderr was redirected (the demo run inside a caller that
    captures its output) never writes into that stream once it is closed."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler's own assignment: stderr is looked up instead
        pass


def configure_logging(level: str | int = "info", stream: IO[str] | None = None, *,
                      json: bool | None = None, journald_prefix: bool | None = None) -> logging.Handler:
    """Route structlog and stdlib logging to ``stream`` (default stderr); returns the handler.

    ``json`` and ``journald_prefix`` default to ``not stream.isatty()``.
    """
    handler: logging.StreamHandler = _CurrentStderr() if stream is None else logging.StreamHandler(stream)
    stream = sys.stderr if stream is None else stream
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    json = (not tty) if json is None else json
    journald_prefix = (not tty) if journald_prefix is None else journald_prefix
    if isinstance(level, str):
        level = logging.getLevelNamesMapping()[level.upper()]

    shared = _shared_processors()
    if json:
        final = [structlog.processors.format_exc_info, structlog.processors.JSONRenderer(sort_keys=False)]
    else:
        final = [structlog.dev.ConsoleRenderer(colors=tty)]
    formatter = JournaldFormatter(
        foreign_pre_chain=shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, *final],
        prefix=journald_prefix,
    )
    handler.setFormatter(formatter)
    setattr(handler, _HANDLER_FLAG, True)

    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, _HANDLER_FLAG, False)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    logging.captureWarnings(True)
    _unsilence_pyusb()

    structlog.configure(
        processors=[structlog.stdlib.filter_by_level, *shared,
                    structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        context_class=dict,
        cache_logger_on_first_use=False,
    )
    return handler
