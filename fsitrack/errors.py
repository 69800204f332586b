"""One exception tree for everything fsitrack raises above the drivers.

Every error a user can meet is an :class:`FsitrackError`, subclassed by *what went
wrong*, not by which module noticed it.  The daemon maps these types to JSON-RPC
error codes (:data:`fsitrack.daemon.errors.RPC_CODES`) and the CLI maps them to
exit codes (:data:`fsitrack.cli.common.EXIT_CODES`), by type and never by message
text.  The drivers keep their own tree (:mod:`fsitrack.drivers.errors`: a device
lost, a timeout, a refused command), which both maps treat as one more kind.

Where an older module raised a built-in type (``ValueError`` for bad input,
``OSError`` for storage), the class keeps it as a second base, so an ``except
ValueError`` written against the old code still catches it.

This module imports nothing: every layer may use it.
"""

from __future__ import annotations

import errno as errno_mod
import os

#: Process exit codes, the same for the CLI and the daemon (README promises them): 0 success;
#: 1 ran and failed; 2 bad usage or bad input; 3 the daemon is not running.
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NO_DAEMON = 0, 1, 2, 3

__all__ = [
    "EXIT_FAILED",
    "EXIT_NO_DAEMON",
    "EXIT_OK",
    "EXIT_USAGE",
    "AccessDenied",
    "BadInput",
    "CalibrationError",
    "CalibrationFileError",
    "Cancelled",
    "ConfigInputError",
    "CorruptRunError",
    "DaemonNotRunning",
    "FsitrackError",
    "MeasurementError",
    "NoRun",
    "NotFound",
    "PreflightError",
    "QueueFullError",
    "RunClosedError",
    "RunIdError",
    "RunInProgress",
    "RunNotFoundError",
    "RunRefused",
    "RunRequestError",
    "SampleIndexError",
    "StorageError",
]


class FsitrackError(Exception):
    """Base of every error fsitrack raises on purpose (drivers excepted)."""


# ------------------------------------------------------------------ the user's input


class BadInput(FsitrackError, ValueError):
    """Input that is not acceptable: a file, a field, a parameter.  The message names it."""


class ConfigInputError(BadInput):
    """Base of :class:`fsitrack.config.ConfigError` (a config file that does not validate)."""


class RunIdError(BadInput):
    """A run id (or mode) that is not a plain name inside the state directory."""


class CalibrationFileError(BadInput):
    """A calibration file is missing, unreadable or lacks a field (the message names both)."""


class SampleIndexError(BadInput):
    """A block whose ``first_index`` leaves a gap or overlaps what was already accepted."""


class NotFound(FsitrackError, LookupError):
    """Something asked for by name does not exist."""


class RunNotFoundError(NotFound):
    """No run with that id."""


# ------------------------------------------------------------------ refused now


class RunRefused(FsitrackError, RuntimeError):
    """``run.start`` cannot start a run now (the message says why)."""


class RunInProgress(RunRefused):
    """A run is already in progress; ``run_id`` names it."""

    def __init__(self, message: str, run_id: str | None = None) -> None:
        super().__init__(message)
        self.run_id = run_id


class RunRequestError(BadInput, RunRefused):
    """A run request refused before anything is uploaded; ``field`` names the parameter."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class NoRun(FsitrackError, RuntimeError):
    """``stop``/``abort`` with no run in progress."""


class DaemonNotRunning(FsitrackError, ConnectionError):
    """No daemon is listening on the socket path."""


class Cancelled(FsitrackError):
    """A run was stopped or aborted while it waited (internal: becomes the run's status)."""


# ------------------------------------------------------------------ measuring


class MeasurementError(FsitrackError, RuntimeError):
    """The rig answered but the measurement cannot go on (the message says what to fix)."""

    def __init__(self, message: str, device: str | None = None) -> None:
        super().__init__(message)
        self.device = device


class PreflightError(MeasurementError):
    """The pre-flight check failed; ``device`` names what is at fault."""


class CalibrationError(MeasurementError):
    """The calibration could not be measured (the message says where and why)."""


# ------------------------------------------------------------------ storage


class StorageError(FsitrackError, OSError):
    """A disk error while storing a run: ``filename`` and ``errno`` name the file and the cause.

    Raised to the caller on the next append, flush or close after the writer
    thread hit it.  Everything fsynced before it is still readable.
    """

    def __init__(self, err: int | None, strerror: str, filename: str | os.PathLike, doing: str = ""):
        OSError.__init__(self, err, strerror, str(filename))
        self.doing = doing

    @property
    def code(self) -> str:
        """The errno's name (``ENOSPC``, ``EACCES``, ``EROFS``, ``ENOENT``, ...), or ``?``."""
        return errno_mod.errorcode.get(self.errno, str(self.errno)) if self.errno is not None else "?"

    def __str__(self) -> str:
        what = f" while {self.doing}" if self.doing else ""
        return f"[{self.code}] {self.strerror}: {self.filename}{what}"

    @classmethod
    def wrap(cls, e: BaseException, filename: str | os.PathLike, doing: str) -> StorageError:
        if isinstance(e, StorageError):
            return e
        if isinstance(e, OSError):
            return cls(e.errno, e.strerror or str(e), e.filename or filename, doing)
        return cls(None, f"{type(e).__name__}: {e}", filename, doing)


class AccessDenied(FsitrackError, PermissionError):
    """This account may not read or write a file a command needs: ``filename`` names it, the
    message says what was being done and what would work (exit code 1)."""

    def __init__(self, filename: str | os.PathLike, doing: str, hint: str = "") -> None:
        PermissionError.__init__(self, errno_mod.EACCES, "permission denied", str(filename))
        self.doing = doing
        self.hint = hint

    def __str__(self) -> str:
        return f"permission denied: {self.filename} ({self.doing})" + (f"; {self.hint}" if self.hint else "")

    @classmethod
    def of(cls, e: PermissionError, doing: str, hint: str = "") -> AccessDenied:
        if isinstance(e, AccessDenied):
            return e
        return cls(e.filename or "?", doing, hint)


class QueueFullError(FsitrackError, RuntimeError):
    """The writer queue is full: the block was NOT accepted (retry it, or stop the run)."""


class RunClosedError(FsitrackError, RuntimeError):
    """The writer was already closed."""


class CorruptRunError(FsitrackError, ValueError):
    """A stored file has damage in the middle (not just a torn tail); the message says where."""
