"""Typed errors of the Zaber stage driver.

Every class derives from :class:`StageError` (``device = "stage"``) and from
the shared kind in :mod:`fsitrack.drivers.errors`, so a caller can catch
``StageTimeout`` precisely or every device's ``DeviceTimeout`` at once.

Mapping from the wire (see ``docs/drivers/stage.md``):

* reply flag ``RJ`` with a reason (``BADDATA``, ``PARKED``, ...) -> :class:`CommandRejected`
* a line whose ``:CC`` checksum does not match -> :class:`ChecksumMismatch`
* fault flags ``F*`` and the unexpected-limit warning ``WL`` -> :class:`MovementFailed`
* ``WR`` (no reference position) / ``WH`` (not homed) on a motion -> :class:`NotHomed`
* no reply within the bounded time -> :class:`StageTimeout`
* the serial port vanished -> :class:`StageLost`
* a request refused before sending (limits, bad config) -> :class:`StageConfigError`
"""

from __future__ import annotations

from fsitrack.drivers.errors import (
    ConfigurationError,
    DeviceError,
    DeviceLost,
    DeviceTimeout,
    ProtocolError,
)


class StageError(DeviceError):
    """Base of every Zaber stage error."""

    device = "stage"


class StageProtocolError(StageError, ProtocolError):
    """The stage answered with bytes that break the ASCII protocol."""


class ChecksumMismatch(StageProtocolError):
    """A message carried a ``:CC`` checksum that does not match its bytes."""

    def __init__(self, message: str, *, line: bytes = b"") -> None:
        super().__init__(message)
        self.line = line


class CommandRejected(StageProtocolError):
    """The device replied ``RJ``; ``reason`` is its rejection reason (e.g. ``BADDATA``)."""

    def __init__(self, command: str, reason: str, *, warning: str = "--") -> None:
        super().__init__(f"stage rejected {command!r}: {reason} (flag {warning})")
        self.command = command
        self.reason = reason
        self.warning = warning


class MovementFailed(StageError):
    """A fault flag (``F*``) or an unexpected limit (``WL``) ended or forbids motion."""

    def __init__(self, message: str, *, flag: str) -> None:
        super().__init__(message)
        self.flag = flag


class NotHomed(StageError):
    """The axis has no reference position (``WR``) or was not homed (``WH``)."""

    def __init__(self, message: str, *, flag: str) -> None:
        super().__init__(message)
        self.flag = flag


class StageTimeout(StageError, DeviceTimeout):
    """No matching reply arrived within the bounded time.  ``asked_at``: when the caller asked
    for the unanswered request, on the transport's clock (the stage's), if known."""

    def __init__(self, message: str, *, asked_at: float | None = None) -> None:
        super().__init__(message)
        self.asked_at = asked_at


class StageLost(StageError, DeviceLost):
    """The serial port went away (unplugged, pty closed, read/write failed)."""


class StageConfigError(StageError, ConfigurationError):
    """Refused before anything was sent; ``field`` names the offending value."""

    def __init__(self, message: str, *, field: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
