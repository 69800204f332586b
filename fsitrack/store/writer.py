"""Crash-safe run storage: one directory per run, append-only raw data, stop.json last.

Layout and byte formats are specified in ``docs/run-format.md``; in short::

    <state_dir>/runs/<run_id>/
        manifest.json    config, plan parameters and hashes, versions, devices, metadata
        plan.npz         the plan (fsitrack.io.plan_file.save), when the run has one
        samples.f64      raw bucket values, CRC-checked records (RECORD_HEADER + float64 payload)
        background.f64   background values, same records
        stage.csv        t_s,position_mm
        events.jsonl     one JSON object per line
        results/         fsitrack.io.results.write_results
        writer.lock      flock held by the live writer (recovery skips locked runs)
        stop.json        written LAST; a run without it is open or was interrupted

The acquisition thread hands blocks to :meth:`RunWriter.append_samples`, which
only validates, copies and enqueues them (a bounded queue: a full queue raises
:class:`QueueFullError`, nothing is ever dropped silently).  A writer thread
appends whole records and calls ``os.fsync`` at least every ``fsync_interval``
seconds and on close.  A disk error (ENOSPC, EACCES, EROFS, EIO) does not drop
anything: the writer holds what it could not write in memory (bounded), shows the
fault as :attr:`RunWriter.error` (a :class:`StorageError` naming file and errno),
retries, and writes the held data in order once the disk takes it; a run
directory deleted under an open run is re-created from the writer's open files;
a close whose ``stop.json`` cannot be written stays pending and is finished by
the writer as soon as it can.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import errno as errno_mod
import fcntl
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fsitrack.errors import QueueFullError, RunClosedError, SampleIndexError, StorageError
from fsitrack.io import results as results_io
from fsitrack.io.atomic import Share, atomic_write
from fsitrack.io.jsonable import json_default
from fsitrack.io.results import write_json
from fsitrack.io.runformat import (
    _RESERVED_MANIFEST_KEYS,
    _STOP_KEYS,
    BACKGROUND,
    EVENT_KINDS,
    EVENTS,
    KIND_BACKGROUND,
    KIND_SAMPLES,
    LOCK,
    MANIFEST,
    PLAN,
    RESULTS,
    SAMPLES,
    STAGE,
    STAGE_HEADER,
    STOP,
    TRUTH,
    WRITER_STATUSES,
    _utc_iso,
    encode_record,
    encode_truth,
)
from fsitrack.store.space import raw_bytes_needed, require_free

if TYPE_CHECKING:
    from fsitrack.store.plans import PlanStore
    from fsitrack.store.store import RunStore

log = logging.getLogger("fsitrack.store")

# Indirections the tests replace to simulate ENOSPC, EROFS, a hung disk.
_os_write = os.write
_os_fsync = os.fsync



def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        _os_fsync(fd)
    finally:
        os.close(fd)


def _write_all(fd: int, data: bytes | memoryview) -> None:
    view = memoryview(data)
    while view:
        n = _os_write(fd, view)
        view = view[n:]





# --------------------------------------------------------------------------- writer


def _save_plan(plan, run_dir: Path, plans: PlanStore) -> dict:
    """``plan.npz``: a hard link to the plan's one stored copy (:mod:`fsitrack.store.plans`; a copy
    across file systems), made durable; returns the manifest's ``plan`` section."""
    how = plans.link_into(plan, run_dir / PLAN)
    _fsync_dir(run_dir)
    return {"params": dataclasses.asdict(plan.params), "param_hash": plan.param_hash,
            "content_sha256": plan.content_sha256, "length": int(plan.sequence.size),
            "patterns_per_frame": int(plan.params.patterns_per_frame), "file": PLAN,
            "stored": os.path.relpath(how["stored"], run_dir.parent.parent), "linked": how["linked"]}


@dataclass(frozen=True)
class Durable:
    """What the last successful fsync made durable."""

    samples: int
    background: int
    stage_rows: int
    events: int
    time: float  # wall clock (unix) when that fsync returned

    @property
    def time_iso(self) -> str | None:
        return _utc_iso(self.time) if self.time else None


class _Sink:
    """One append-only file owned by the writer thread, and what still waits to reach it.

    Chunks (whole records, whole lines) are pushed in order and written by :meth:`drain`.
    A write that fails leaves what it wrote in the file and the rest of the chunk held, so
    the next attempt continues the same record where the file stops (O_APPEND): a disk that
    fills in the middle of a record, once freed, gets the rest of it and no torn record.
    """

    def __init__(self, path: Path, share: Share) -> None:
        self.path = path
        self.share = share
        # read + write: a deleted run directory is rebuilt by copying what this fd still holds
        self.fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, share.file_mode)
        share.file(self.fd)
        self.size = os.fstat(self.fd).st_size  # bytes known to be in the file
        self.dirty = False
        self.chunks: collections.deque[list] = collections.deque()  # [data, bytes done, count]
        self.held = 0  # bytes pushed but not yet in the file
        self.count = 0  # samples or lines of the chunks completely written
        self._suspect = False  # a write failed: check the file size before the next one

    def push(self, data: bytes, count: int) -> None:
        if data:
            self.chunks.append([data, 0, count])
            self.held += len(data)

    def drain(self) -> None:
        """Write every held chunk; an OSError leaves the rest held and is raised."""
        if self._suspect and self.chunks:
            # a failed write(2) writes nothing, but should a part have reached the file after all,
            # continue behind it rather than write it twice
            extra = os.fstat(self.fd).st_size - self.size
            c = self.chunks[0]
            if 0 < extra <= len(c[0]) - c[1]:
                c[1] += extra
                self.size += extra
                self.held -= extra
        self._suspect = False
        while self.chunks:
            c = self.chunks[0]
            view = memoryview(c[0])[c[1]:]
            while view:
                try:
                    n = _os_write(self.fd, view)
                except OSError:
                    self._suspect = True
                    raise
                view = view[n:]
                c[1] += n
                self.size += n
                self.held -= n
                self.dirty = True
            self.count += c[2]
            self.chunks.popleft()

    def sync(self) -> None:
        if self.dirty:
            _os_fsync(self.fd)
            self.dirty = False

    def deleted(self) -> bool:
        return os.fstat(self.fd).st_nlink == 0

    def replace_from_open_fd(self) -> None:
        """Re-create the file at its path with everything the (deleted) open file holds, and
        write to the new file from now on."""
        self.fd = _copy_back(self.fd, self.path, os.O_RDWR | os.O_APPEND, self.share)
        self.size = os.fstat(self.fd).st_size

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.fd)


def _copy_back(old_fd: int, path: Path, flags: int, share: Share, mode: int | None = None) -> int:
    """Copy what ``old_fd`` holds to a new file at ``path`` (temp file, fsync, rename); close
    ``old_fd`` and return the new file's fd (opened with ``flags``).  On an error the old fd
    stays open and valid, and the temp file is removed."""
    tmp = path.with_name(f".{path.name}.rebuild.tmp")
    new = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, share.file_mode)
    try:
        share.file(new, mode)
        off = 0
        while chunk := os.pread(old_fd, 1 << 20, off):
            _write_all(new, chunk)
            off += len(chunk)
        _os_fsync(new)
        os.rename(tmp, path)
    except BaseException:
        os.close(new)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    os.close(new)
    fd = os.open(path, flags | os.O_CLOEXEC)
    os.close(old_fd)
    return fd


_CLOSE = object()
_DISCARD = object()


def _event_line(kind: str, message: str, fields: Mapping[str, Any]) -> bytes:
    t = time.time()
    doc = {"t": t, "time": _utc_iso(t), "kind": kind, "message": str(message), "fields": dict(fields)}
    line = (json.dumps(doc, default=json_default, sort_keys=True) + "\n").encode()
    if b"\n" in line[:-1]:  # json.dumps escapes newlines; belt and braces
        raise ValueError("event line would contain a raw newline")
    return line


def _fault_doc(err: StorageError) -> dict:
    return {"file": err.filename, "errno": err.errno, "code": errno_mod.errorcode.get(err.errno or -1),
            "doing": err.doing, "message": str(err)}


class RunWriter:
    """Writes one run.  Create with :meth:`RunStore.create_run`.

    ``append_samples``, ``append_stage`` and ``event`` never block: they enqueue
    for the writer thread, or raise :class:`QueueFullError`.  Thread-safe.

    A disk error never makes them refuse data: what cannot be written is held in memory
    (at most ``max_held_bytes``, then :class:`QueueFullError`) and written, in order, once
    the disk takes it again.  The writer retries by itself every ``retry_interval`` seconds
    (after a short bounded retry that absorbs transients); :attr:`error` is the fault while it
    lasts, :meth:`flush` raises it.  A run directory deleted while the run is open is
    re-created from the writer's open files.  :meth:`close` writes ``stop.json`` once
    everything else is on disk; while the disk refuses, the close is *pending* and finished
    by the writer thread as soon as it can (:attr:`close_pending`, :meth:`wait_closed`).
    """

    def __init__(self, store: RunStore, run_id: str, path: Path, manifest: dict, *,
                 patterns_per_frame: int | None, lock_fd: int, fsync_interval: float,
                 queue_size: int, max_record_samples: int,
                 on_fsync: Callable[[Durable], None] | None,
                 retry_interval: float = 1.0, max_held_bytes: int = 256 << 20,
                 plan_fd: int | None = None) -> None:
        self.store = store
        self.run_id = run_id
        self.path = path
        self.manifest = manifest
        self.fsync_interval = float(fsync_interval)
        self.retry_interval = float(retry_interval)
        self.max_held_bytes = int(max_held_bytes)
        self.max_record_samples = int(max_record_samples)
        self._ppf = patterns_per_frame
        self._lock_fd = lock_fd
        self._plan_fd = plan_fd
        self._on_fsync = on_fsync
        self._q: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._lock = threading.Lock()
        self._next_index = 0
        self._background_written = False
        self._closed = False
        self._close_req: tuple[str, str, dict, float] | None = None
        self._close_tried = threading.Event()
        self._done = threading.Event()
        self._stop_doc: dict | None = None
        self._error: StorageError | None = None
        self._faults: list[dict] = []
        self._rebuilds: list[dict] = []
        self._results_written = False
        self._close_deferred = False
        self._next_retry = 0.0
        self._durable = Durable(0, 0, 0, 0, 0.0)
        self._sinks = {name: _Sink(path / fn, store.share) for name, fn in
                       ((SAMPLES, SAMPLES), (BACKGROUND, BACKGROUND), (STAGE, STAGE), (EVENTS, EVENTS))}
        self._seq = {SAMPLES: 0, BACKGROUND: 0}
        if self._sinks[STAGE].size == 0:
            self._sinks[STAGE].push(STAGE_HEADER, 0)
        self._thread = threading.Thread(target=self._run, name=f"fsitrack-store-{run_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ caller side

    @property
    def samples_accepted(self) -> int:
        return self._next_index

    @property
    def durable(self) -> Durable:
        return self._durable

    @property
    def error(self) -> StorageError | None:
        """The storage fault that is stopping the writer now (None once it has cleared)."""
        return self._error

    @property
    def faults(self) -> list[dict]:
        """Every storage fault of this run so far: file, errno, code, message, since, cleared."""
        return [dict(f) for f in self._faults]

    @property
    def held_bytes(self) -> int:
        """Bytes accepted but not yet written to the files (waiting for the disk)."""
        return sum(s.held for s in self._sinks.values())

    @property
    def held_samples(self) -> int:
        return self._next_index - self._sinks[SAMPLES].count

    @property
    def close_pending(self) -> bool:
        """Closed by the caller, but ``stop.json`` is not written yet (the disk refuses)."""
        return self._closed and not self._done.is_set()

    def _check(self) -> None:
        if self._closed:
            raise RunClosedError(f"run {self.run_id} is closed")

    def _put(self, item: tuple) -> None:
        held = self.held_bytes
        if held > self.max_held_bytes:
            raise QueueFullError(
                f"run {self.run_id}: {held} bytes are held in memory waiting for the disk "
                f"({self._error or 'slow disk'}); this item was NOT stored")
        try:
            self._q.put_nowait(item)
        except queue.Full:
            raise QueueFullError(
                f"run {self.run_id}: writer queue full ({self._q.maxsize} items); the disk is not "
                f"keeping up and this item was NOT stored") from None

    def append_samples(self, first_index: int, values: np.ndarray) -> None:
        """Accept ``values`` as samples ``first_index, first_index+1, ...``.

        Raises :class:`SampleIndexError` on a gap or overlap, :class:`QueueFullError`
        when the writer is behind or holds ``max_held_bytes`` (the block is not accepted).
        A disk error does not refuse the block: see :attr:`error`.
        """
        block = np.array(values, dtype="<f8", copy=True)
        if block.ndim != 1:
            raise ValueError(f"samples must be 1-D, got shape {block.shape}")
        first_index = int(first_index)
        with self._lock:
            self._check()
            if first_index != self._next_index:
                kind = "gap" if first_index > self._next_index else "overlap"
                raise SampleIndexError(
                    f"run {self.run_id}: block starts at sample {first_index} but {self._next_index} "
                    f"samples were accepted ({kind} of {abs(first_index - self._next_index)} samples)")
            if block.size == 0:
                return
            self._put((SAMPLES, first_index, block))
            self._next_index += block.size

    def write_background(self, values: np.ndarray) -> None:
        """Store the background (one value per displayed pattern), once, before or during the run."""
        block = np.array(values, dtype="<f8", copy=True)
        if block.ndim != 1:
            raise ValueError(f"background must be 1-D, got shape {block.shape}")
        with self._lock:
            self._check()
            if self._background_written:
                raise SampleIndexError(f"run {self.run_id}: the background was already written")
            self._put((BACKGROUND, 0, block))
            self._background_written = True

    def append_stage(self, t_s, position_mm) -> None:
        """Append stage positions: one ``(t, mm)`` pair, or equal-length arrays as one queue item."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        mm = np.atleast_1d(np.asarray(position_mm, dtype=np.float64))
        if t.shape != mm.shape or t.ndim != 1:
            raise ValueError(f"stage log: {t.shape} times for {mm.shape} positions")
        blob = "".join(f"{a!r},{b!r}\n" for a, b in zip(t.tolist(), mm.tolist(), strict=True)).encode()
        with self._lock:
            self._check()
            self._put((STAGE, blob))

    def event(self, kind: str, message: str, **fields: Any) -> None:
        """Append one line to events.jsonl: ``{"t", "time", "kind", "message", "fields"}``."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {kind!r}")
        line = _event_line(kind, message, fields)
        with self._lock:
            self._check()
            self._put((EVENTS, line))

    def _ask(self, what: str, timeout: float | None) -> None:
        done = threading.Event()
        try:
            self._q.put((what, done), timeout=timeout)
        except queue.Full:
            raise TimeoutError(f"run {self.run_id}: writer queue still full after {timeout} s") from None
        if not done.wait(timeout):
            raise TimeoutError(f"run {self.run_id}: {what} did not finish in {timeout} s")

    def flush(self, timeout: float | None = None) -> Durable:
        """Write and fsync everything accepted so far; returns what is durable.  Blocks.

        Raises :class:`StorageError` when the disk refuses (the data stays held)."""
        with self._lock:
            self._check()
        self._ask("flush", timeout)
        err = self._error
        if err is not None:
            raise err
        return self._durable

    def retry(self, timeout: float | None = None) -> bool:
        """Try the held writes (and a pending close) now; True when nothing is left waiting."""
        if self._done.is_set():
            return True
        with contextlib.suppress(TimeoutError):
            self._ask("retry", timeout)
        return self._done.is_set() or (not self._closed and self._error is None)

    def wait_closed(self, timeout: float | None = None) -> bool:
        """Wait until ``stop.json`` is written; True if it is."""
        return self._done.wait(timeout)

    def write_truth(self, truth: Mapping[str, np.ndarray]) -> None:
        """``truth.csv`` (:func:`~fsitrack.io.runformat.encode_truth`), atomically and fsynced like
        every other file of the run; raises :class:`StorageError` while the disk refuses."""
        data = encode_truth(dict(truth))
        try:
            atomic_write(self.path / TRUTH, lambda f: f.write(data), share=self.store.share)
        except OSError as e:
            raise StorageError.wrap(e, self.path / TRUTH, "writing truth.csv") from e

    def require_room(self, n_samples: int) -> None:
        """The last gate before the DAQ streams: raise the fault the writer holds, or
        :class:`StorageError` unless ``n_samples`` raw values (and 1 MB of slack) fit now."""
        if self.error is not None:
            raise self.error
        require_free(self.path, raw_bytes_needed(n_samples) + (1 << 20),
                     "checking free space before acquiring", "the acquisition")

    def save_plan(self, plan) -> None:
        """Store the plan when it is known only after the run was created (built or loaded
        from the cache while the run is ``preparing``): ``plan.npz``, then ``manifest.json``
        rewritten with its ``plan`` section.  Once per run."""
        with self._lock:
            self._check()
            if self.manifest.get("plan") is not None:
                raise ValueError(f"run {self.run_id} already has a plan")
        try:
            doc = _save_plan(plan, self.path, self.store.plans)
            manifest = {**self.manifest, "plan": doc}
            write_json(self.path / MANIFEST, manifest, self.store.share)
            plan_fd = os.open(self.path / PLAN, os.O_RDONLY | os.O_CLOEXEC)
        except OSError as e:
            raise StorageError.wrap(e, self.path / PLAN, "saving the plan") from e
        self.manifest = manifest
        self._ppf = doc["patterns_per_frame"]
        self._plan_fd = plan_fd

    def update_manifest(self, **sections: Any) -> None:
        """Add sections known only once the rig is open (``devices``, ``calibration``) to
        ``manifest.json`` (rewritten atomically); raises :class:`StorageError` while the disk refuses."""
        clash = sorted(set(sections) & set(_RESERVED_MANIFEST_KEYS))
        if clash:
            raise ValueError(f"manifest keys {clash} are filled in by the store")
        manifest = {**self.manifest, **sections}
        try:
            json.dumps(manifest, default=json_default)
        except (TypeError, ValueError) as e:
            raise ValueError(f"manifest is not JSON-serialisable: {e}") from e
        try:
            write_json(self.path / MANIFEST, manifest, self.store.share)
        except OSError as e:
            raise StorageError.wrap(e, self.path / MANIFEST, "updating the manifest") from e
        self.manifest = manifest

    def write_results(self, image: np.ndarray, edges: np.ndarray, traj: Mapping[str, np.ndarray],
                      t_s: np.ndarray, summary: Mapping,
                      truth: Mapping[str, np.ndarray] | None = None,
                      truth_image: np.ndarray | None = None) -> dict[str, Path]:
        """:func:`fsitrack.io.results.write_results` into ``results/``, then fsync every file.

        Flushes first, so a deleted run directory is re-created before results go into it;
        raises :class:`StorageError` while the disk refuses."""
        self.flush()
        outdir = self.path / RESULTS
        try:
            paths = results_io.write_results(outdir, image, edges, traj, t_s, summary, truth,
                                              truth_image=truth_image, share=self.store.share)
            for p in paths.values():
                fd = os.open(p, os.O_RDONLY)
                try:
                    _os_fsync(fd)
                finally:
                    os.close(fd)
            _fsync_dir(outdir)
            _fsync_dir(self.path)
        except OSError as e:
            raise StorageError.wrap(e, outdir, "writing results") from e
        self._results_written = True
        return paths

    def close(self, status: str = "success", reason: str = "", **fields: Any) -> dict | None:
        """Flush, fsync, and write ``stop.json`` last.  Idempotent.

        ``status`` is one of ``success``, ``stopped``, ``aborted``, ``failed``
        (``interrupted`` belongs to recovery).  Returns the stop document.  When the disk
        refuses the last writes or ``stop.json``, the close is pending (:attr:`close_pending`):
        the document returned is the one that will be written, and the writer thread writes
        the held data and then ``stop.json`` as soon as the disk takes them (it retries every
        ``retry_interval`` s; :meth:`RunStore.retry_pending` asks at once).  Disk errors are
        not raised here: see :attr:`error` and the ``storage_faults`` of the document.
        """
        if status not in WRITER_STATUSES:
            raise ValueError(f"close status must be one of {WRITER_STATUSES}, got {status!r}")
        clash = sorted(set(fields) & _STOP_KEYS)
        if clash:
            raise ValueError(f"close fields {clash} are filled in by the writer")
        try:
            json.dumps(fields, default=json_default)
        except (TypeError, ValueError) as e:
            raise ValueError(f"close fields are not JSON-serialisable: {e}") from e
        with self._lock:
            if self._closed:
                self._close_tried.wait()
                return self._stop_doc
            self._closed = True
        self._close_req = (status, reason, fields, time.time())
        self._q.put((EVENTS, _event_line("state", f"closed: {status}", {"reason": reason})))
        self._q.put(_CLOSE)  # the writer thread always drains the queue: these puts do not hang
        self._close_tried.wait()
        return self._stop_doc

    def _discard(self) -> None:
        """Stop the thread and close the files without a stop record (a run that never started)."""
        self._closed = True
        self._q.put(_DISCARD)
        self._thread.join()
        for fd in (self._lock_fd, self._plan_fd):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is None:
            self.close("success")
            return
        self.close("failed", f"{type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        unsynced_since: float | None = None
        closing = False
        while True:
            now = time.monotonic()
            timeout = None
            if self._error is not None:  # the retry interval paces the attempts, not the fsync deadline
                timeout = max(0.0, self._next_retry - now)
            elif unsynced_since is not None:
                timeout = max(0.0, unsynced_since + self.fsync_interval - now)
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = None
            items = [] if item is None else [item]
            while len(items) < 4096:  # drain what is already queued, to merge blocks into records
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    break
            if any(it is _DISCARD for it in items):
                for s in self._sinks.values():
                    s.close()
                return
            close_now = any(it is _CLOSE for it in items)
            closing = closing or close_now
            asks = [it for it in items if it is not _CLOSE and it[0] in ("flush", "retry")]
            data = [it for it in items if it is not _CLOSE and it[0] not in ("flush", "retry")]
            if data:
                self._encode(data)
                if unsynced_since is None:
                    unsynced_since = time.monotonic()
            now = time.monotonic()
            if self._error is None or asks or close_now or now >= self._next_retry:
                sync = (closing or bool(asks) or self._error is not None
                        or (unsynced_since is not None and now - unsynced_since >= self.fsync_interval))
                if self._attempt(sync, closing) and sync:
                    unsynced_since = None
            for _, ev in asks:
                ev.set()
            if closing:
                self._close_tried.set()
                if self._done.is_set():
                    return

    def _encode(self, data: list[tuple]) -> None:
        """Queue items into the sinks: samples merged into records, lines as they are."""
        runs: dict[str, list[np.ndarray]] = {SAMPLES: [], BACKGROUND: []}
        firsts: dict[str, int] = {}

        def records() -> None:
            for name, kind in ((SAMPLES, KIND_SAMPLES), (BACKGROUND, KIND_BACKGROUND)):
                if not runs[name]:
                    continue
                arr = np.concatenate(runs[name]) if len(runs[name]) > 1 else runs[name][0]
                first, step = firsts[name], self.max_record_samples
                for lo in range(0, arr.size, step):
                    part = arr[lo:lo + step]
                    self._sinks[name].push(encode_record(kind, self._seq[name], first + lo, part), part.size)
                    self._seq[name] += 1
                runs[name] = []

        for it in data:
            name = it[0]
            if name in runs:
                if not runs[name]:
                    firsts[name] = it[1]
                runs[name].append(it[2])
            else:  # stage rows and events are newline-terminated lines
                self._sinks[name].push(it[1], it[1].count(b"\n"))
        records()

    def _attempt(self, sync: bool, closing: bool = False) -> bool:
        """Write what is held (and fsync, check that the files are still linked, and when closing
        write ``stop.json``); a few quick tries absorb a transient.  False, with :attr:`error`
        set, while the disk still refuses."""
        tries = 3
        for i in range(tries):
            try:
                self._drain_all()
                if sync or closing:
                    self._sync_all()
                    if self._rebuild_if_deleted():
                        self._drain_all()  # the writer's own event about it
                        self._sync_all()
                    self._synced()
                if closing:
                    self._write_stop()
                break
            except OSError as e:
                err = StorageError.wrap(e, self.path, "writing")
                if i + 1 < tries:
                    time.sleep(0.02 * (i + 1))
        else:
            if closing:
                self._close_deferred = True
            self._set_fault(err)
            if closing:
                self._stop_doc = self._stop_document()
            return False
        if self._error is not None:
            self._clear_fault(note=not closing)
        elif i > 0:  # a transient the quick retry absorbed: logged, and kept with the run
            now = _utc_iso(time.time())
            f = {**_fault_doc(err), "since": now, "cleared": now, "absorbed_by_retry": i}
            self._faults.append(f)
            log.warning("run %s: %s; absorbed by retry %d", self.run_id, err, i)
            if not closing:
                self._note("warning", f"storage: {err}; absorbed by a retry", storage_fault=f)
        if closing:
            self._finish_close()
        return True

    def _drain_all(self) -> None:
        for s in self._sinks.values():
            try:
                s.drain()
            except OSError as e:
                raise StorageError.wrap(e, s.path, "appending") from e

    def _sync_all(self) -> None:
        for s in self._sinks.values():
            try:
                s.sync()
            except OSError as e:
                raise StorageError.wrap(e, s.path, "fsync") from e

    def _synced(self) -> None:
        c = {name: s.count for name, s in self._sinks.items()}
        self._durable = Durable(c[SAMPLES], c[BACKGROUND], c[STAGE], c[EVENTS], time.time())
        if self._on_fsync is not None:
            try:
                self._on_fsync(self._durable)
            except Exception:  # a broken callback must not stop the storage
                log.exception("run %s: on_fsync callback failed", self.run_id)

    def _note(self, kind: str, message: str, **fields: Any) -> None:
        """An event from the writer itself (written with the next attempt)."""
        self._sinks[EVENTS].push(_event_line(kind, message, fields), 1)

    def _set_fault(self, e: BaseException) -> None:
        err = StorageError.wrap(e, self.path, "writing")
        self._next_retry = time.monotonic() + self.retry_interval
        last = self._faults[-1] if self._faults else None
        if self._error is None or last is None or last["errno"] != err.errno:
            log.error("run %s: %s; %d bytes held in memory, retrying every %g s", self.run_id, err,
                      self.held_bytes, self.retry_interval)
            self._faults.append({**_fault_doc(err), "since": _utc_iso(time.time()), "cleared": None})
        self._error = err

    def _clear_fault(self, note: bool = True) -> None:
        now = _utc_iso(time.time())
        for f in self._faults:
            f["cleared"] = f["cleared"] or now
        f = self._faults[-1]
        log.warning("run %s: storage fault cleared (%s); the held data is written", self.run_id, f["message"])
        self._error = None
        if note:
            self._note("warning", f"storage: {f['message']}; cleared, the held data was written and "
                       "nothing was lost", storage_fault=f)
            with contextlib.suppress(OSError):  # else written with the next attempt
                self._sinks[EVENTS].drain()

    def _rebuild_if_deleted(self) -> bool:
        """Re-create the run directory (and its parents) from the writer's open files when the
        run's files lost their links (``rm -rf`` of the run or of the whole state directory)."""
        gone = [s for s in self._sinks.values() if s.deleted()]
        if not gone:
            return False
        share = self.store.share
        missing = []
        p = self.path
        while not p.exists() and p != p.parent:
            missing.append(p)
            p = p.parent
        for d in reversed(missing):
            share.mkdir(d, exist_ok=True)
        for s in gone:
            s.replace_from_open_fd()
        lock_gone = os.fstat(self._lock_fd).st_nlink == 0
        if lock_gone:
            fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, share.file_mode)
            share.file(fd)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.close(self._lock_fd)
            self._lock_fd = fd
        if not (self.path / MANIFEST).exists():
            write_json(self.path / MANIFEST, self.manifest, share)
        if self._plan_fd is not None and not (self.path / PLAN).exists():
            self._plan_fd = self._restore_plan(share)
        lost = [RESULTS + "/"] if self._results_written and not (self.path / RESULTS).exists() else []
        p = self.path
        while p != self.store.state_dir.parent and p != p.parent:  # the new entries, up to the state dir
            _fsync_dir(p)
            p = p.parent
        what = {"files": sorted(s.path.name for s in gone), "lost": lost, "time": _utc_iso(time.time())}
        self._rebuilds.append(what)
        log.warning("run %s: the run directory %s was deleted while the run was open; re-created it from "
                    "the writer's open files (%s)", self.run_id, self.path, ", ".join(what["files"]))
        self._note("warning", f"storage: the run directory {self.path} was deleted while the run was open; "
                   "re-created from the writer's open files, no sample lost"
                   + (f" ({', '.join(lost)} could not be restored)" if lost else ""), rebuilt=what)
        return True

    def _restore_plan(self, share: Share) -> int:
        """``plan.npz`` after the run directory was deleted: the plan's stored copy
        (``state/plans/``) still holds the run's plan under other links, so the run links it again
        (the deleted name was only one link); a copy of what the run holds open when the stored copy
        is gone or is another file.  Returns the plan's fd."""
        stored = (self.manifest.get("plan") or {}).get("stored")
        held = os.fstat(self._plan_fd)
        if stored and held.st_nlink > 0:
            src = self.store.state_dir / stored
            try:
                st = os.stat(src)
                if (st.st_dev, st.st_ino) == (held.st_dev, held.st_ino):
                    os.link(src, self.path / PLAN)
                    return self._plan_fd
            except OSError:
                pass  # a copy instead
        return _copy_back(self._plan_fd, self.path / PLAN, os.O_RDONLY, share, 0o440)

    def _stop_document(self) -> dict:
        """``stop.json`` as it stands now (the document :meth:`close` returns while it is pending)."""
        status, reason, fields, t_req = self._close_req
        d = self._durable
        stop = {
            "status": status, "reason": reason,
            "end_time": _utc_iso(t_req),
            "samples_written": d.samples,
            "samples_accepted": self._next_index,
            "frames": d.samples // self._ppf if self._ppf else None,
            "background_samples": d.background, "stage_rows": d.stage_rows, "events": d.events,
            "last_fsync_time": d.time_iso,
        }
        if self._faults:  # as they will stand once this file is written: every fault cleared
            now = _utc_iso(time.time())
            faults = [{**f, "cleared": f["cleared"] or now} for f in self._faults]
            stop.update(storage_error=faults[0], storage_faults=faults,
                        samples_lost=self._next_index - d.samples)
        if self._rebuilds:
            stop["storage_rebuilt"] = self._rebuilds
        if self._close_deferred:
            stop["stop_deferred"] = {"requested": _utc_iso(t_req), "written": _utc_iso(time.time()),
                                     "seconds": round(time.time() - t_req, 3)}
        stop.update(fields)
        return stop

    def _write_stop(self) -> None:
        """Write ``stop.json``: everything else is on disk.  Raises OSError (the close stays pending)."""
        stop = self._stop_doc = self._stop_document()
        if any(s.deleted() for s in self._sinks.values()):
            raise StorageError(errno_mod.ENOENT, "the run directory was deleted", self.path,
                               "writing stop.json")
        try:
            write_json(self.path / STOP, stop, self.store.share)
        except OSError as e:  # named stop.json, not its temp file
            raise StorageError(e.errno, e.strerror or str(e), self.path / STOP, "writing stop.json") from e

    def _finish_close(self) -> None:
        for s in self._sinks.values():
            s.close()
        self.store._forget(self.run_id)
        with contextlib.suppress(OSError):
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
        for fd in (self._lock_fd, self._plan_fd):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        if self._close_deferred:
            log.warning("run %s: stop.json written %s s after the close was asked", self.run_id,
                        self._stop_doc["stop_deferred"]["seconds"])
        self._done.set()


