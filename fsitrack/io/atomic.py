"""Atomic, durable file replacement: temp file, fsync, rename, fsync of the directory; and
:class:`Share`, the modes and group of files other accounts read (a run, the plan store).

After a crash or power loss the target holds either its old content or the
complete new content, never a torn mix.
"""

from __future__ import annotations

import contextlib
import logging
import os
import stat
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

log = logging.getLogger("fsitrack.store")

_warned: set[tuple[str, int]] = set()
_warned_lock = threading.Lock()


def _warn_once(what: str, err: OSError, target: object) -> None:
    key = (what, err.errno or 0)
    with _warned_lock:
        if key in _warned:
            return
        _warned.add(key)
    log.warning("sharing: cannot %s %s (%s); group members may not read it. (Logged once.)",
                what, target, err.strerror or err)


@dataclass(frozen=True)
class Share:
    """How the files and directories that group members read are made (docs/run-format.md,
    "Permissions"): files ``file_mode`` (0640), directories ``dir_mode`` (2750: setgid, so what
    is made inside inherits the group), both in group ``gid`` (None: the process's own group,
    nothing is chowned).

    Best effort by design: an account that may not set the group (not a member of it, or
    ``chmod g+s`` refused by a seccomp filter such as systemd's ``RestrictSUIDSGID=``) keeps its
    own group and the setgid bit the directory inherited, logs it once, and stores the run
    anyway; nothing acquired ever waits on a permission bit."""

    file_mode: int = 0o640
    dir_mode: int = 0o2750
    gid: int | None = None

    def file(self, target: int | str | os.PathLike, mode: int | None = None) -> None:
        """Give a file (an open fd, or a path) its mode and group."""
        mode = self.file_mode if mode is None else mode
        is_fd = isinstance(target, int)
        try:
            if self.gid is not None:
                st = os.fstat(target) if is_fd else os.stat(target)
                if st.st_gid != self.gid:
                    try:
                        if is_fd:
                            os.fchown(target, -1, self.gid)
                        else:
                            os.chown(target, -1, self.gid)
                    except PermissionError as e:
                        _warn_once(f"set group {self.gid} of", e, "a run file")
            if is_fd:
                os.fchmod(target, mode)
            else:
                os.chmod(target, mode)
        except OSError as e:
            _warn_once("set the mode of", e, "a run file")

    def dir(self, path: str | os.PathLike) -> None:
        """Give a directory its mode and group; the setgid bit is kept when it was inherited."""
        try:
            st = os.stat(path)
            if self.gid is not None and st.st_gid != self.gid:
                try:
                    os.chown(path, -1, self.gid)
                except PermissionError as e:
                    _warn_once(f"set group {self.gid} of", e, path)
                st = os.stat(path)
            if stat.S_IMODE(st.st_mode) == self.dir_mode:
                return
            try:
                os.chmod(path, self.dir_mode)
            except PermissionError as e:  # setgid refused (seccomp): the rest of the mode still
                _warn_once("set the setgid bit of", e, path)
                os.chmod(path, (self.dir_mode & 0o777) | (st.st_mode & stat.S_ISGID))
        except OSError as e:
            _warn_once("set the mode of", e, path)

    def mkdir(self, path: str | os.PathLike, exist_ok: bool = False) -> None:
        """``os.mkdir`` and :meth:`dir`."""
        try:
            os.mkdir(path, self.dir_mode & 0o777)
        except FileExistsError:
            if not exist_ok:
                raise
        self.dir(path)


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory so a rename inside it is durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def default_file_mode() -> int:
    """What ``open()`` would give a new file: 0666 less the umask (read without changing it)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    return 0o644


def atomic_write(path: str | os.PathLike, write: Callable[[IO[Any]], None], binary: bool = True, *,
                 share: Share | None = None, mode: int | None = None) -> Path:
    """Replace ``path`` with what ``write(f)`` writes, atomically and durably.

    The file gets ``mode``, else ``share``'s file mode and group, else what ``open()`` would give
    it (0666 less the umask; the temp file alone would be 0600) -- before it is renamed into
    place, so no reader ever meets it with other permissions."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        if share is not None:
            share.file(fd, mode)
        else:
            os.fchmod(fd, default_file_mode() if mode is None else mode)
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path
