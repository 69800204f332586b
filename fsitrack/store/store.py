"""All runs under ``<state_dir>/runs``: create, list, read, recover (``docs/run-format.md``)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import platform
import shutil
import socket
import threading
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

import fsitrack
from fsitrack.errors import CorruptRunError, RunIdError, RunNotFoundError, StorageError
from fsitrack.io.atomic import Share
from fsitrack.io.jsonable import json_default
from fsitrack.io.results import write_json
from fsitrack.io.runformat import (
    _ID_COUNTER_RE,
    _RESERVED_MANIFEST_KEYS,
    BACKGROUND,
    DEFAULT_MAX_RECORD_SAMPLES,
    EVENTS,
    FORMAT,
    KIND_BACKGROUND,
    KIND_SAMPLES,
    LOCK,
    MANIFEST,
    MAX_RECORD_SAMPLES,
    PLAN,
    RECORD_HEADER,
    RECOVERY_REASON,
    RESULTS,
    SAMPLES,
    STAGE,
    STOP,
    RecordScan,
    RunInfo,
    StageLog,
    _assemble,
    _check_stop,
    _clean_prefix,
    _utc_iso,
    read_events_file,
    read_json,
    read_samples_file,
    read_stage_file,
    scan_records,
    validate_run_id,
)
from fsitrack.store.plans import PlanStore
from fsitrack.store.space import free_bytes, require_free, space_needed
from fsitrack.store.writer import (
    Durable,
    RunWriter,
    _fault_doc,
    _fsync_dir,
    _save_plan,
    _write_all,
)

log = logging.getLogger("fsitrack.store")

# --------------------------------------------------------------------------- store


class RunStore:
    """All runs under ``<state_dir>/runs``."""

    def __init__(self, state_dir: str | os.PathLike, share: Share | None = None) -> None:
        self.state_dir = Path(state_dir).absolute()
        self.runs_dir = self.state_dir / "runs"
        #: the modes and group of everything the store writes (docs/run-format.md, "Permissions")
        self.share = share or Share()
        #: each plan once, hard-linked into the runs (docs/run-format.md, "Plans")
        self.plans = PlanStore(self.state_dir / "plans", self.share)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self._usage: tuple[float, dict] | None = None
        self._live: dict[str, RunWriter] = {}
        self._live_lock = threading.Lock()
        self.last_refusal: dict | None = None  # the last check_writable that failed, until one passes
        self._notes: list[str] = []  # what the store repaired, told in the next run's events

    def share_dirs(self) -> None:
        """The state directory, ``runs/`` and ``plans/`` in the share's group and modes (2750):
        what the daemon does at start-up, so a group member reads every run (best effort)."""
        for d in (self.state_dir, self.runs_dir):
            self.share.dir(d)
        with contextlib.suppress(OSError):
            self.share.mkdir(self.plans.root, exist_ok=True)

    def _forget(self, run_id: str) -> None:
        with self._live_lock:
            self._live.pop(run_id, None)

    # ------------------------------------------------------------------ health

    def _ensure_runs_dir(self) -> None:
        """Re-create ``runs/`` (and the state directory) when they were deleted."""
        if self.runs_dir.is_dir():
            return
        try:
            self.runs_dir.mkdir(parents=True, exist_ok=True)
            self.share.dir(self.runs_dir)
            _fsync_dir(self.runs_dir.parent)
        except OSError as e:
            raise StorageError.wrap(e, self.runs_dir, "re-creating the runs directory") from e
        log.warning("%s was missing (deleted?): re-created it", self.runs_dir)
        self._notes.append(f"storage: {self.runs_dir} was missing (deleted?) and was re-created "
                           f"at {_utc_iso(time.time())}")

    def check_writable(self, need_bytes: int = 0) -> None:
        """Raise :class:`StorageError` (directory and errno) unless a run can be stored now:
        ``runs/`` exists (re-created if it was deleted), a file can be created and written in
        it, and ``need_bytes`` are free.  The kernel decides (a probe file), not the modes."""
        try:
            self._ensure_runs_dir()
            probe = self.runs_dir / f".probe-{os.getpid()}-{threading.get_ident()}"
            try:
                fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
                try:
                    _write_all(fd, b"\0")
                finally:
                    os.close(fd)
            except OSError as e:  # named by the directory, not by the probe file
                raise StorageError(e.errno, e.strerror or str(e), self.runs_dir,
                                   "creating a file in it") from e
            finally:
                with contextlib.suppress(OSError):
                    os.unlink(probe)
            require_free(self.runs_dir, need_bytes, "checking free space")
        except StorageError as e:
            self.last_refusal = {**_fault_doc(e), "time": _utc_iso(time.time())}
            raise
        self.last_refusal = None

    def check_can_store(self, n_samples: int) -> None:
        """:meth:`check_writable` with room for a run of ``n_samples`` raw values (samples plus
        background): what ``run.start`` asks before anything is built."""
        self.check_writable(space_needed(n_samples))

    def require_room(self, n_samples: int, doing: str = "checking free space") -> int:
        """Raise :class:`StorageError` unless a run of ``n_samples`` raw values (samples plus
        background) fits in the state directory now; returns the free bytes."""
        return require_free(self.state_dir, space_needed(n_samples), doing)

    def pending(self) -> list[RunWriter]:
        """Writers with a storage fault or a close still waiting for the disk."""
        with self._live_lock:
            live = list(self._live.values())
        return [w for w in live if w.error is not None or w.close_pending]

    def retry_pending(self, timeout: float | None = 5.0) -> list[str]:
        """Ask every pending writer to retry now; returns the ids still pending."""
        out = []
        for w in self.pending():
            if not w.retry(timeout):
                out.append(w.run_id)
        return out

    def health(self) -> dict:
        """What ``status`` shows about storage (cheap: a statvfs and the live writers)."""
        try:
            free = free_bytes(self.state_dir) / 1e6
        except OSError:
            free = None
        runs = [{"run_id": w.run_id, "error": str(w.error) if w.error is not None else None,
                 "code": w.error.code if w.error is not None else None,
                 "held_samples": w.held_samples, "held_bytes": w.held_bytes,
                 "close_pending": w.close_pending} for w in self.pending()]
        problem = next((f"run {r['run_id']}: {r['error']}" for r in runs if r["error"]), None)
        if problem is None and self.last_refusal is not None:
            problem = self.last_refusal["message"]
        return {"state_dir": str(self.state_dir), "free_mb": free, "ok": problem is None and not runs,
                "problem": problem, "pending": runs, "last_refusal": self.last_refusal,
                "disk": self.disk_usage()}

    def disk_usage(self, max_age_s: float = 5.0) -> dict:
        """What the runs and the stored plans take on disk, each file once (a plan linked into many
        runs counts once): ``runs``, ``runs_mb`` (the run directories, their links to stored plans
        not counted), ``plans``, ``plans_mb``, ``used_mb`` (the two), ``unshared_mb`` (what every
        run's own copy of its plan would take), ``free_mb``.  Measured at most every ``max_age_s``
        (``status`` is polled)."""
        now = time.monotonic()
        if self._usage is not None and now - self._usage[0] < max_age_s:
            return self._usage[1]
        try:
            doc = self._measure_usage()
        except OSError as e:  # status never breaks on it: the figure is missing, and why
            doc = {"error": f"{type(e).__name__}: {e}"}
        self._usage = (now, doc)
        return doc

    def _measure_usage(self) -> dict:
        seen: set[tuple[int, int]] = set()
        plans_bytes = runs_bytes = names_bytes = 0
        n_plans = 0
        for x in self.plans.entries():
            with contextlib.suppress(OSError):
                st = os.stat(self.plans.path(x["digest"]))
                seen.add((st.st_dev, st.st_ino))
                plans_bytes += st.st_blocks * 512
                n_plans += 1
        n_runs = 0
        for rid in self._ids():  # a listing the disk refuses is the caller's OSError
            n_runs += 1
            for root, _dirs, files in os.walk(self.runs_dir / rid):
                for name in files:
                    try:
                        st = os.lstat(os.path.join(root, name))
                    except OSError:
                        continue
                    names_bytes += st.st_blocks * 512
                    key = (st.st_dev, st.st_ino)
                    if key not in seen:
                        seen.add(key)
                        runs_bytes += st.st_blocks * 512
        try:
            free = free_bytes(self.state_dir) / 1e6
        except OSError:
            free = None
        return {"runs": n_runs, "runs_mb": runs_bytes / 1e6, "plans": n_plans,
                "plans_mb": plans_bytes / 1e6, "used_mb": (runs_bytes + plans_bytes) / 1e6,
                "unshared_mb": names_bytes / 1e6, "free_mb": free}

    def delete_run(self, run_id: str) -> dict:
        """Delete a closed run's directory, then the stored plans no run links any more (a plan
        another run still uses stays: its ``plan.npz`` is a name of the same file).  Refuses a
        run a writer holds open.  Returns ``{"run_id", "plans_removed"}``."""
        path = self.run_dir(run_id)
        if not path.is_dir():
            raise RunNotFoundError(f"no run {run_id!r} in {self.runs_dir}")
        with self._live_lock:
            live = run_id in self._live
        if not live and (path / LOCK).exists():
            fd = os.open(path / LOCK, os.O_RDONLY | os.O_CLOEXEC)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                live = True
            finally:
                os.close(fd)
        if live:
            raise StorageError(errno.EBUSY, "the run is open (a writer holds it)", path, "deleting the run")
        try:
            shutil.rmtree(path)
            _fsync_dir(self.runs_dir)
        except OSError as e:
            raise StorageError.wrap(e, path, "deleting the run") from e
        self._usage = None
        return {"run_id": run_id, "plans_removed": self.plans.prune()}

    def run_dir(self, run_id: object) -> Path:
        """The directory of ``run_id``; raises :class:`RunIdError` for anything but a plain name
        that stays inside the state directory (symlinks included)."""
        rid = validate_run_id(run_id)
        p = self.runs_dir / rid
        real_root = os.path.realpath(self.runs_dir)
        if os.path.dirname(os.path.realpath(p)) != real_root:
            raise RunIdError(f"run id {rid!r} resolves outside {self.runs_dir}")
        return p

    def _new_id(self, mode: str, t: float) -> str:
        stamp = datetime.fromtimestamp(t, UTC).strftime("%Y%m%dT%H%M%SZ")
        n = 0
        for name in os.listdir(self.runs_dir):
            m = _ID_COUNTER_RE.match(name)
            if m:
                n = max(n, int(m.group(1)))
        return f"{stamp}-{n + 1:04d}-{mode}"

    def create_run(self, mode: str, manifest: Mapping[str, Any] | None = None, plan=None, *,
                   run_id: str | None = None, fsync_interval: float = 0.5, queue_size: int = 1024,
                   max_record_samples: int = DEFAULT_MAX_RECORD_SAMPLES,
                   on_fsync: Callable[[Durable], None] | None = None, retry_interval: float = 1.0,
                   max_held_bytes: int = 256 << 20) -> RunWriter:
        """Create ``runs/<run_id>/`` with manifest.json (and plan.npz) and return its writer.

        ``manifest`` is the caller's JSON-able part (``config``, ``devices``,
        ``metadata`` with sample/operator/notes, ...); run id, mode, start time,
        versions and plan parameters are added here.
        """
        validate_run_id(mode, "mode")
        if run_id is not None:
            self.run_dir(run_id)
        if not fsync_interval > 0 or not 1 <= int(max_record_samples) <= MAX_RECORD_SAMPLES:
            raise ValueError("fsync_interval must be > 0 and max_record_samples in 1..2**24")
        caller = dict(manifest or {})
        clash = sorted(set(caller) & set(_RESERVED_MANIFEST_KEYS))
        if clash:
            raise ValueError(f"manifest keys {clash} are filled in by the store")
        try:
            json.dumps(caller, default=json_default)
        except (TypeError, ValueError) as e:
            raise ValueError(f"manifest is not JSON-serialisable: {e}") from e
        self.retry_pending(timeout=5.0)  # a deferred close finishes before the next run, if it can
        self._ensure_runs_dir()
        t = time.time()
        for _ in range(1000):
            rid = run_id or self._new_id(mode, t)
            path = self.run_dir(rid)
            try:
                self.share.mkdir(path)
                break
            except FileExistsError:
                if run_id is not None:
                    raise FileExistsError(f"run {run_id} already exists") from None
            except OSError as e:
                raise StorageError.wrap(e, path, "creating the run") from e
        else:  # pragma: no cover
            raise RuntimeError("could not allocate a run id")
        lock_fd = plan_fd = writer = None
        try:
            _fsync_dir(self.runs_dir)
            lock_fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, self.share.file_mode)
            self.share.file(lock_fd)
            fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            plan_doc = _save_plan(plan, path, self.plans) if plan is not None else None
            if plan_doc is not None:  # kept open: a deleted run directory gets it back from here
                plan_fd = os.open(path / PLAN, os.O_RDONLY | os.O_CLOEXEC)
            ppf = plan_doc["patterns_per_frame"] if plan_doc else None
            doc = {
                "format": FORMAT, "run_id": rid, "mode": mode,
                "start_time": _utc_iso(t), "start_unix": t,
                "versions": {"fsitrack": fsitrack.__version__, "numpy": np.__version__,
                             "python": platform.python_version()},
                "host": socket.gethostname(),
                "plan": plan_doc,
                "files": {"samples": SAMPLES, "background": BACKGROUND, "stage": STAGE,
                          "events": EVENTS, "results": RESULTS + "/", "stop": STOP},
                "writer": {"fsync_interval_s": float(fsync_interval),
                           "max_record_samples": int(max_record_samples),
                           "record_header_bytes": RECORD_HEADER},
                **caller,
            }
            write_json(path / MANIFEST, doc, self.share)
            writer = RunWriter(self, rid, path, doc, patterns_per_frame=ppf, lock_fd=lock_fd,
                               fsync_interval=fsync_interval, queue_size=queue_size,
                               max_record_samples=max_record_samples, on_fsync=on_fsync,
                               retry_interval=retry_interval, max_held_bytes=max_held_bytes,
                               plan_fd=plan_fd)
            _fsync_dir(path)
        except BaseException as e:
            # nothing was acquired into it: the half-made run goes, rather than stay as a ghost run
            if writer is not None:
                writer._discard()
            else:
                for fd in (lock_fd, plan_fd):
                    if fd is not None:
                        os.close(fd)
            shutil.rmtree(path, ignore_errors=True)
            with contextlib.suppress(OSError):
                _fsync_dir(self.runs_dir)
            if isinstance(e, OSError):
                raise StorageError.wrap(e, path, "creating the run") from e
            raise
        with self._live_lock:
            self._live[rid] = writer
        writer.event("state", "run created", mode=mode)
        while self._notes:
            writer.event("warning", self._notes.pop(0))
        return writer

    # ------------------------------------------------------------------ reading

    def _ids(self) -> list[str]:
        out = []
        try:
            names = sorted(os.listdir(self.runs_dir))
        except FileNotFoundError:  # deleted under the daemon: no runs (re-created by the next run)
            return []
        for name in names:
            try:
                p = self.run_dir(name)
            except RunIdError:
                continue
            if p.is_dir():
                out.append(name)
        return out

    def get(self, run_id: str) -> RunInfo:
        """The run's manifest, stop document and paths; raises :class:`RunNotFoundError`."""
        path = self.run_dir(run_id)
        if not path.is_dir():
            raise RunNotFoundError(f"no run {run_id!r} in {self.runs_dir}")
        manifest = read_json(path / MANIFEST)
        stop = read_json(path / STOP)
        if stop is not None:
            _check_stop(path / STOP, stop)
        mode = (manifest or {}).get("mode") or run_id.rsplit("-", 1)[-1]
        if stop is not None:
            samples = int(stop.get("samples_written", 0))
        else:
            samples = scan_records(path / SAMPLES, KIND_SAMPLES, verify=False).samples
        return RunInfo(run_id, path, mode, (manifest or {}).get("start_time"),
                       stop["status"] if stop is not None else "open", samples,
                       reason=(stop or {}).get("reason"), end_time=(stop or {}).get("end_time"),
                       manifest=manifest, stop=stop)

    def list_runs(self) -> list[RunInfo]:
        """Every run, oldest first (run ids sort by start time).  A run whose manifest or
        stop.json cannot be parsed is listed with status ``"unreadable"`` and the reason."""
        out = []
        for rid in self._ids():
            try:
                out.append(self.get(rid))
            except CorruptRunError as e:
                out.append(RunInfo(rid, self.runs_dir / rid, rid.rsplit("-", 1)[-1], None,
                                   "unreadable", 0, reason=str(e)))
        return out

    def scan_samples(self, run_id: str) -> RecordScan:
        return scan_records(self.run_dir(run_id) / SAMPLES, KIND_SAMPLES)

    def read_samples(self, run_id: str, on_corrupt: str = "raise") -> np.ndarray:
        """Every sample up to the last complete, CRC-valid record.

        A torn tail (the trace of a crash) is ignored and logged; see
        :meth:`scan_samples` for the full report.  Damage before the tail raises
        :class:`CorruptRunError` unless ``on_corrupt`` is ``"truncate"`` (samples
        before the damage) or ``"nan"`` (damaged samples as NaN, the rest in place).
        """
        return _assemble(self.scan_samples(run_id), on_corrupt, "samples")

    def read_background(self, run_id: str, on_corrupt: str = "raise") -> np.ndarray | None:
        """The background, or None when the run has none."""
        return read_samples_file(self.run_dir(run_id) / BACKGROUND, KIND_BACKGROUND, on_corrupt)

    def read_stage_log(self, run_id: str) -> StageLog:
        return read_stage_file(self.run_dir(run_id) / STAGE)

    def read_events(self, run_id: str) -> list[dict]:
        return read_events_file(self.run_dir(run_id) / EVENTS)

    # ------------------------------------------------------------------ recovery

    def recover_interrupted(self) -> list[str]:
        """Give every open run that no live writer holds a ``stop.json`` with status
        ``interrupted``; returns their ids.  Called by the daemon at start-up."""
        out = []
        for rid in self._ids():
            path = self.run_dir(rid)
            if (path / STOP).exists():
                continue
            with self._live_lock:
                if rid in self._live:
                    continue
            lock_fd = None
            try:
                lock_fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, self.share.file_mode)
                try:
                    fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # a writer in another process holds it: the run is live
                self._mark_interrupted(rid, path)
                out.append(rid)
            except OSError as e:
                raise StorageError.wrap(e, path, "recovering an interrupted run") from e
            finally:
                if lock_fd is not None:
                    os.close(lock_fd)
        return out

    def _mark_interrupted(self, rid: str, path: Path) -> None:
        scan = scan_records(path / SAMPLES, KIND_SAMPLES)
        try:
            manifest = read_json(path / MANIFEST)
        except CorruptRunError:
            manifest = None
        ppf = ((manifest or {}).get("plan") or {}).get("patterns_per_frame")
        mtimes = [p.stat().st_mtime for p in path.iterdir() if p.is_file() and p.name != LOCK]
        contiguous = _clean_prefix(scan)
        stop = {
            "status": "interrupted", "reason": RECOVERY_REASON,
            "end_time": _utc_iso(time.time()),
            "last_write_time": _utc_iso(max(mtimes)) if mtimes else None,
            "samples_written": contiguous,
            "frames": contiguous // ppf if ppf else None,
            "records": scan.records,
            "torn_tail_bytes": scan.torn_tail_bytes,
            "problems": [str(p) for p in scan.problems],
            "last_fsync_time": None,
            "manifest_found": manifest is not None,
        }
        write_json(path / STOP, stop, self.share)
        log.warning("run %s: %s, marked interrupted (%d samples, torn tail %d bytes)",
                    rid, RECOVERY_REASON, contiguous, scan.torn_tail_bytes)
