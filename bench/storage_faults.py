"""Storage faults through the daemon: the disk full, the run's state directory deleted or read-only.

Each row starts ``fsitrack daemon --config FILE`` as a child process (the shipped sim config
shrunk to 32 x 32, ``tests/reliability/test_faults_process.write_config``) and talks to it only
through its socket.  The fault is real, made from outside the daemon at the row's phase:

* ``disk_full`` — the state dir is a small tmpfs (mounted here, unmounted after); a filler
  file takes every free byte.  Cleared by deleting the filler.
* ``run_dir_deleted`` / ``state_dir_deleted`` — ``rm -rf`` of the run's directory / of the
  whole state directory.  Nothing to clear.
* ``read_only`` — the daemon runs as an unprivileged user (``nobody``; root ignores modes)
  owning the state dir, and ``runs/`` (and the run's directory, when there is one) lose their
  write bits.  Cleared by giving them back.
* ``read_only_mount`` — a read-only bind mount over the state dir (EROFS, root included).
  Cleared by unmounting it.

Phases: ``before`` (the fault is there when ``run.start`` comes), ``upload`` (at the first
upload progress event), ``armed`` (a monitor run, once it is armed: its background is stored,
the stage is carrying the object in), ``acquiring`` (on the run's own ``state -> acquiring``
event, not a poll of ``status``: on the *realtime* bench clock at 2 kHz, so the acquisition
lasts 2.6 s and the phase can be hit from outside; the fast bench acquires a 32 x 32 run in
about a millisecond of wall time),
``finishing`` (every sample is on disk, the stage program still runs: the fault hits the stage
log, the results and stop.json).

Per row: while the fault lasts a second ``run.start`` must be refused naming the directory and
errno (persistent faults); the fault is cleared; the faulted run's stop.json must appear by the
daemon's own retry (nobody asks); then the next run must succeed.  Measured:

* **samples delivered** — ``samples_delivered`` of the run's stop.json: every value of every
  block the run's acquisition loop received from the DAQ, counted there, before storage;
* **samples readable** — ``RunStore.read_samples(run)`` (strict: damage raises) after the fault
  is gone and stop.json is written;
* **samples lost** = delivered - readable.  Besides, the readable samples must be an exact prefix
  of the next (healthy) run's samples: the bench is deterministic (seeded noise, a fresh bench per
  run, no stage motion in these requests), so a stored sample that was altered, shifted or
  invented shows as a mismatch;
* **daemon alive** — a thread asks ``status`` every 0.1 s for the whole row: every call answered;
* **next run ok** — the run after the fault succeeds, not degraded.

    python bench/storage_faults.py              # every row; last line {"rows", "held", "samples_lost"}
    python bench/storage_faults.py disk_full@acquiring read_only@before

Needs root (mount, chown, setpriv); rows that cannot run here say why (``skipped``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

_ROOT = Path(__file__).resolve().parents[1]
for _p in (_ROOT / "tests", _ROOT / "tests" / "reliability"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from harness import DaemonProcess  # noqa: E402
from test_faults_process import write_config  # noqa: E402

from fsitrack.daemon.client import Client  # noqa: E402
from fsitrack.daemon.rpc import STORAGE_UNAVAILABLE, RpcError  # noqa: E402
from fsitrack.io.runformat import scan_records  # noqa: E402
from fsitrack.store.store import RunStore  # noqa: E402

RECOVERED, DEGRADED, FAILED, REFUSED = "recovered", "degraded", "failed", "refused"
WAIT = 120.0  # failure guard for every wait (a realtime run takes ~13 s), never a threshold
FRAMES = 514
L = FRAMES * 10  # samples of one run: 514 frames of 6 tracking + 4 imaging patterns
TMPFS_SIZE = "96m"  # > the 64 MB margin the pre-checks ask for, small enough to fill fast
NOBODY = 65534

TRACK = {"mode": "track", "frames": FRAMES, "steps": 4, "stage": {"kind": "none"}}
#: 'armed': background (2.6 s), then armed until the stage carries the object in (~1.3 s)
#: (every field named: the shipped config's [run_defaults.monitor] is the demo's 128 x 128 recipe)
MONITOR = {"mode": "monitor", "frames": FRAMES, "steps": 4, "arm_timeout_s": 30.0, "sampling": "sequential",
           "threshold": {"value": 5.0, "unit": "sigma", "consecutive": 20},
           "exit_below_threshold": False, "exit_frames": 20,
           "stage": {"kind": "single_pass", "start_mm": 0.0, "end_mm": 40.0, "speed_mm_s": 10.0}}
#: 'finishing': once warm, the samples are all in within ~50 ms and the stage program keeps the
#: run acquiring ~1 s more (the row makes one warm-up run first: the first run of a daemon
#: compiles the pipeline and takes seconds over its samples, eating that window)
TRACK_STAGE = {"mode": "track", "frames": FRAMES, "steps": 4,
               "stage": {"kind": "back_and_forth", "start_mm": 16.0, "end_mm": 30.0, "speed_mm_s": 20.0,
                         "legs": 40}}


@dataclass(frozen=True)
class Row:
    fault: str    # disk_full | run_dir_deleted | state_dir_deleted | read_only | read_only_mount
    phase: str    # before | upload | armed | acquiring | finishing
    outcome: str  # recovered | degraded | failed | refused
    code: str = ""  # the errno name the reason / refusal must carry
    why: str = ""   # one line: why this outcome

    @property
    def id(self) -> str:
        return f"{self.fault}@{self.phase}"

    @property
    def clock(self) -> str:
        return "realtime" if self.phase in ("upload", "armed", "acquiring") else "fast"

    @property
    def persistent(self) -> bool:
        """The fault stays until it is cleared (a deletion is over once it is done)."""
        return self.fault in ("disk_full", "read_only", "read_only_mount")

    @property
    def request(self) -> dict:
        return {"finishing": TRACK_STAGE, "armed": MONITOR}.get(self.phase, TRACK)


ROWS: tuple[Row, ...] = (
    Row("disk_full", "before", REFUSED, "ENOSPC", "run.start checks free space (space_needed)"),
    Row("disk_full", "upload", FAILED, "ENOSPC", "the pre-flight finds no room: nothing acquired"),
    Row("disk_full", "armed", FAILED, "ENOSPC",
        "the last gate before the DAQ streams finds no room: nothing acquired, the background kept"),
    Row("disk_full", "acquiring", FAILED, "ENOSPC",
        "acquisition stops at the first refused write; the delivered samples are held, "
        "written once the disk has room, then stop.json"),
    Row("disk_full", "finishing", DEGRADED, "ENOSPC",
        "every sample is on disk; results not written (rebuild with fsitrack reconstruct); "
        "stage log, events and stop.json held and written later"),
    Row("run_dir_deleted", "upload", RECOVERED, "",
        "the writer re-creates the directory from its open files at the next fsync"),
    Row("run_dir_deleted", "acquiring", RECOVERED, "",
        "the writer re-creates the directory from its open files at the next fsync"),
    Row("run_dir_deleted", "finishing", RECOVERED, "",
        "the writer re-creates the directory from its open files at the next fsync"),
    Row("state_dir_deleted", "before", RECOVERED, "", "run.start re-creates runs/"),
    Row("state_dir_deleted", "acquiring", RECOVERED, "",
        "the writer re-creates state dir, runs/ and the run from its open files"),
    Row("read_only", "before", REFUSED, "EACCES", "run.start probes runs/ with a file"),
    Row("read_only", "upload", DEGRADED, "EACCES",
        "the run's files are already open, so every sample is stored; results not written; "
        "stop.json written once writable"),
    Row("read_only", "acquiring", DEGRADED, "EACCES",
        "open files keep taking samples; results not written; stop.json written once writable"),
    Row("read_only", "finishing", DEGRADED, "EACCES",
        "every sample is on disk; results not written; stop.json written once writable"),
    Row("read_only_mount", "before", REFUSED, "EROFS", "run.start probes runs/ with a file"),
)


# ------------------------------------------------------------------ what this machine allows


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def mount_problem() -> str | None:
    """Why a tmpfs or bind mount cannot be made here (None: it can)."""
    if os.geteuid() != 0:
        return "not root: mount(8) needs CAP_SYS_ADMIN"
    d = tempfile.mkdtemp(prefix="fsi-mountprobe-")
    try:
        r = _run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", d])
        if r.returncode:
            return f"mount -t tmpfs refused: {r.stderr.strip()}"
        _run(["umount", d])
        return None
    finally:
        os.rmdir(d)


def unprivileged_problem() -> str | None:
    """Why the daemon cannot run as ``nobody`` here (None: it can): the user, setpriv, and the
    interpreter and package readable by it."""
    if os.geteuid() != 0:
        return "not root: cannot start a daemon as another user"
    if shutil.which("setpriv") is None:
        return "setpriv (util-linux) is not installed"
    r = _run(["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", sys.executable,
              "-c", "import fsitrack.daemon.daemon"])
    if r.returncode:
        return (f"user {NOBODY} cannot import fsitrack with {sys.executable} "
                f"(check the permissions of the venv and the source tree): {r.stderr.strip()[-300:]}")
    return None


def skip_reason(row: Row) -> str | None:
    if row.fault in ("disk_full", "read_only_mount"):
        return mount_problem()
    if row.fault == "read_only":
        return unprivileged_problem()
    return None


# ------------------------------------------------------------------ the setup of one row


def fill(directory: Path) -> Path:
    """Take every free byte of ``directory``'s file system with one file; returns its path."""
    path = directory / "filler"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        for size in (1 << 20, 4096, 1):
            chunk = b"\0" * size
            while True:
                try:
                    os.write(fd, chunk)
                except OSError:
                    break
    finally:
        os.close(fd)
    return path


class Setup:
    """The row's directory, config, mounts and ownership; the fault's injection and clearing."""

    def __init__(self, row: Row, workdir: Path) -> None:
        self.row = row
        self.dir = workdir
        self.state = workdir / "state"
        self.sock = workdir / "sock" / "control.sock"  # outside the state dir: see docs/reliability.md
        self.user = (NOBODY, NOBODY) if row.fault == "read_only" else None
        self.mounts: list[Path] = []
        self.ro_mount: Path | None = None
        self.filler: Path | None = None
        self.run_dir: Path | None = None
        self.chmodded: list[Path] = []

    def __enter__(self) -> Setup:
        self.dir.mkdir(parents=True, exist_ok=True)
        os.chmod(self.dir, 0o755)  # the unprivileged daemon must reach its config and state
        cfg = write_config(self.dir)
        text = cfg.read_text().replace('path = "control.sock"', f'path = "{self.sock}"', 1)
        if self.row.clock == "realtime":  # 2 kHz: the 5140-sample acquisition lasts 2.6 s
            text = text.replace('clock = "fast"', 'clock = "realtime"', 1)
            text = text.replace("pattern_rate_hz = 20000.0", "pattern_rate_hz = 2000.0", 1)
        cfg.write_text(text)
        os.chmod(cfg, 0o644)
        self.cfg = cfg
        for d in (self.state, self.sock.parent, self.dir / "numba"):
            d.mkdir(exist_ok=True)
        if self.row.fault == "disk_full":
            self._mount(["-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs"], self.state)
        if self.user is not None:
            for d in (self.state, self.sock.parent, self.dir / "numba"):
                os.chown(d, *self.user)
        return self

    def _mount(self, args: list[str], target: Path) -> None:
        r = _run(["mount", *args, str(target)])
        if r.returncode:
            raise RuntimeError(f"mount {' '.join(args)} {target}: {r.stderr.strip()}")
        self.mounts.append(target)

    def daemon(self) -> DaemonProcess:
        env = {"NUMBA_CACHE_DIR": str(self.dir / "numba")}  # the package dir is not the user's
        return DaemonProcess(self.cfg, socket=self.sock, user=self.user, env=env)

    def client(self, timeout: float = 30.0) -> Client:
        return Client(self.sock, timeout=timeout)

    def inject(self, run_id: str | None) -> str:
        """Make the fault; returns what was done."""
        f = self.row.fault
        self.run_dir = self.state / "runs" / run_id if run_id else None
        if f == "disk_full":
            self.filler = fill(self.state)
            return f"filled the tmpfs ({self.filler.stat().st_size} bytes)"
        if f == "run_dir_deleted":
            shutil.rmtree(self.run_dir)
            return f"rm -rf {self.run_dir}"
        if f == "state_dir_deleted":
            shutil.rmtree(self.state)
            return f"rm -rf {self.state}"
        if f == "read_only":
            self.chmodded = [p for p in (self.state / "runs", self.run_dir) if p is not None]
            for p in self.chmodded:
                os.chmod(p, 0o555)
            return "chmod a-w " + " ".join(map(str, self.chmodded))
        if f == "read_only_mount":
            r = _run(["mount", "--bind", str(self.state), str(self.state)])
            if r.returncode:
                raise RuntimeError(f"bind mount: {r.stderr.strip()}")
            self.ro_mount = self.state
            r = _run(["mount", "-o", "remount,bind,ro", str(self.state)])
            if r.returncode:
                raise RuntimeError(f"remount ro: {r.stderr.strip()}")
            return f"read-only bind mount over {self.state}"
        raise ValueError(f)

    def clear(self) -> None:
        """Take the fault away."""
        if self.filler is not None:
            self.filler.unlink()
            self.filler = None
        for p in self.chmodded:
            os.chmod(p, 0o755)
        self.chmodded = []
        if self.ro_mount is not None:
            self._umount(self.ro_mount)
            self.ro_mount = None

    def _umount(self, target: Path) -> None:
        if _run(["umount", str(target)]).returncode:
            _run(["umount", "-l", str(target)])  # busy: detach now, gone when the last user is

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(Exception):
            self.clear()
        while self.mounts:
            self._umount(self.mounts.pop())


class StatusWatch:
    """Asks ``status`` every ``period`` s on its own connection; counts what was not answered and
    keeps the storage sections it saw."""

    def __init__(self, setup: Setup, period: float = 0.1) -> None:
        self.setup, self.period = setup, period
        self.asked = self.answered = 0
        self.errors: list[str] = []
        self.storage: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> StatusWatch:
        self._thread.start()
        return self

    def _loop(self) -> None:
        c = None
        while not self._stop.is_set():
            self.asked += 1
            try:
                if c is None:
                    c = self.setup.client(timeout=10.0)
                s = c.call("status")
                self.answered += 1
                st = s.get("storage") or {}
                if not st.get("ok", True):
                    self.storage.append(st)
            except Exception as e:  # not answered: noted, and a fresh connection next time
                self.errors.append(f"{type(e).__name__}: {e}")
                with contextlib.suppress(Exception):
                    c.close()
                c = None
            self._stop.wait(self.period)
        if c is not None:
            c.close()

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(30)

    @property
    def alive(self) -> bool:
        return self.asked > 0 and self.answered == self.asked


# ------------------------------------------------------------------ one row


def _wait(cond, what: str, timeout: float = WAIT):
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(0.02)


def _status(setup: Setup) -> dict:
    with setup.client() as c:
        return c.call("status")


def _start(setup: Setup, request: dict) -> tuple[str | None, RpcError | None]:
    try:
        with setup.client(timeout=WAIT) as c:
            return c.call("run.start", **request)["run_id"], None
    except RpcError as e:
        return None, e


def _idle(setup: Setup, timeout: float = WAIT) -> dict:
    return _wait(lambda: (s := _status(setup))["state"] == "idle" and s, "the daemon never got idle", timeout)


def _inject_at_phase(setup: Setup, row: Row, log: list[str]) -> tuple[str | None, RpcError | None, dict]:
    """Start the faulted run and inject the fault at the row's phase; returns (run_id, refusal,
    what the daemon said when the fault was made)."""
    at: dict[str, Any] = {}
    if row.phase == "before":
        log.append(setup.inject(None))
        run_id, refused = _start(setup, row.request)
        return run_id, refused, at
    if row.phase == "upload":
        with setup.client(timeout=WAIT) as sub:
            events = sub.subscribe(timeout=WAIT)
            run_id, refused = _start(setup, row.request)
            if refused is not None:
                return None, refused, at
            for ev in events:
                if ev.get("kind") == "progress" and ev.get("what") == "upload":
                    at = {"upload_done": ev.get("done"), "upload_total": ev.get("total")}
                    break
            log.append(setup.inject(run_id))
        at["state"] = _status(setup)["state"]
        return run_id, None, at
    if row.phase == "acquiring":
        # on the run's own event, not a status poll: polling for a frame count misses a 0.26 s
        # acquisition on a loaded machine; the run thread publishes the transition itself
        with setup.client(timeout=WAIT) as sub:
            events = sub.subscribe(timeout=WAIT)
            run_id, refused = _start(setup, row.request)
            if refused is not None:
                return None, refused, at
            for ev in events:
                if ev.get("kind") == "state" and ev.get("run_id") == run_id and ev.get("to") in (
                        "acquiring", "finishing", "error", "idle"):
                    at = {"state": ev["to"], "frames_done": 0}
                    break
            log.append(setup.inject(run_id))
        return run_id, None, at
    run_id, refused = _start(setup, row.request)
    if refused is not None:
        return None, refused, at
    if row.phase == "armed":
        s = _wait(lambda: (s := _status(setup))["state"] in ("armed", "acquiring", "idle") and s,
                  "never armed")
        at = {"state": s["state"]}
    elif row.phase == "finishing":
        samples = setup.state / "runs" / run_id / "samples.f64"
        _wait(lambda: scan_records(samples, verify=False).samples == L or _status(setup)["state"] == "idle",
              "the samples never got on disk")
        s = _status(setup)
        at = {"state": s["state"], "samples_on_disk": scan_records(samples, verify=False).samples}
    log.append(setup.inject(run_id))
    return run_id, None, at


def _phase_hit(row: Row, at: dict, stop: dict | None) -> bool:
    """The fault came in the phase the row names (else the row tests another one)."""
    if row.phase == "before":
        return True
    if row.phase == "upload":
        return (at.get("upload_done") is not None and at["upload_done"] < at["upload_total"]) \
            or at.get("state") == "preparing"
    if row.phase == "armed":
        return at.get("state") == "armed" and (stop or {}).get("samples_delivered") == 0
    if row.phase == "acquiring":
        cut = row.fault != "disk_full" or (stop or {}).get("samples_delivered", L) < L
        return at.get("state") == "acquiring" and at.get("frames_done", FRAMES) < FRAMES and cut
    if row.phase == "finishing":
        return at.get("state") == "acquiring" and at.get("samples_on_disk") == L
    return False


def _classify(stop: dict | None, refusal_code: int | None, evidence: bool) -> str:
    if refusal_code is not None:
        return REFUSED if refusal_code == STORAGE_UNAVAILABLE else f"refused ({refusal_code})"
    if stop is None:
        return "open"
    if stop["status"] == "failed":
        return FAILED
    if stop["status"] == "success" and stop.get("degraded"):
        return DEGRADED
    if stop["status"] == "success":
        return RECOVERED if evidence else "unaffected"
    return stop["status"]


def run_row(row: Row, workdir: Path | None = None) -> dict:
    """One row through a daemon child process; a dict for the report (see the module doc)."""
    why = skip_reason(row)
    base = {"row": row.id, "fault": row.fault, "phase": row.phase, "expected": row.outcome}
    if why is not None:
        return {**base, "got": "skipped", "skipped": why, "held": None}
    own = workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="fsi-storage-", dir="/tmp")) if own else workdir
    try:
        with Setup(row, workdir) as setup:
            d = setup.daemon()
            try:
                with StatusWatch(setup) as watch:
                    out = _row(row, setup, d)
                out.update(alive=watch.alive and d.proc.poll() is None, status_asked=watch.asked,
                           status_unanswered=watch.asked - watch.answered, status_errors=watch.errors[:3],
                           status_problem_seen=next((s["problem"] for s in watch.storage if s.get("problem")),
                                                    None),
                           held_in_memory_max=max((p["held_samples"] for s in watch.storage
                                                   for p in s.get("pending", [])), default=0))
            finally:
                d.stop(signal.SIGTERM)
            out["daemon_log_recreated"] = "re-created" in (setup.dir / "daemon.log").read_text()
    finally:
        if own:
            shutil.rmtree(workdir, ignore_errors=True)
    out = {**base, **out}
    return _judge(row, out)


def _row(row: Row, setup: Setup, d: DaemonProcess) -> dict:
    log: list[str] = []
    if row.phase == "finishing":  # warm-up (see TRACK_STAGE)
        _, refused = _start(setup, row.request)
        if refused is not None:
            raise RuntimeError(f"the warm-up run was refused: {refused}")
        _idle(setup)
    n_before = len(RunStore(setup.state).list_runs())
    run_id, refused, at = _inject_at_phase(setup, row, log)
    out: dict[str, Any] = {"injected": log, "at": at, "run_id": run_id,
                           "refusal": str(refused) if refused else None,
                           "refusal_code": refused.code if refused else None}
    if run_id is not None:
        _idle(setup)
    # while the fault lasts: status says what is wrong, and a new run is refused naming it
    out["status_during"] = _status(setup).get("storage")
    if row.persistent:
        again, again_refused = _start(setup, TRACK)
        out["start_during_fault"] = str(again_refused) if again_refused else f"STARTED {again}"
        out["refused_during_fault"] = bool(again_refused and again_refused.code == STORAGE_UNAVAILABLE
                                           and row.code in str(again_refused))
        if again is not None:
            _idle(setup)
    setup.clear()
    store = RunStore(setup.state)
    stop = None
    if run_id is not None:  # the run's stop.json, written by the daemon's own retry (nobody asks)
        info = _wait(lambda: (i := store.get(run_id)).status != "open" and i, "stop.json never written", 60)
        stop = info.stop
    out["stop"] = stop
    out["delivered"] = int((stop or {}).get("samples_delivered", 0))
    samples = store.read_samples(run_id) if run_id is not None else np.empty(0)
    out["readable"] = int(samples.size)
    out["lost"] = out["delivered"] - out["readable"]
    if row.request["mode"] == "monitor" and run_id is not None:  # the background is acquired data too
        bg = store.read_background(run_id)
        shown = any(e["message"] == "background -> armed" for e in store.read_events(run_id))
        out["background_delivered"] = L if shown else 0  # the background phase reads all L or raises
        out["background_readable"] = 0 if bg is None else int(bg.size)
        out["lost"] += out["background_delivered"] - out["background_readable"]
    out["left_a_run"] = len(store.list_runs()) > n_before if run_id is None else None
    events = store.read_events(run_id) if run_id is not None else []
    out["warnings"] = [e["message"] for e in events if e["kind"] in ("warning", "error")]
    if row.fault in ("run_dir_deleted", "state_dir_deleted") and run_id is not None:
        info = store.get(run_id)
        out["plan_restored"] = (info.path / "plan.npz").exists() and info.manifest is not None
    # the next run, once the fault is gone: succeeds, and gives the reference samples
    nxt, nxt_refused = _start(setup, row.request)  # the same request: its samples are the reference
    out["next"] = None
    if nxt is not None:
        out["next"] = _idle(setup)["last_result"]
        ref = store.read_samples(nxt)
        out["prefix"] = bool(samples.size <= ref.size and np.array_equal(samples, ref[:samples.size]))
        if out.get("background_readable"):
            out["background_same"] = bool(np.array_equal(store.read_background(run_id),
                                                          store.read_background(nxt)))
    else:
        out["next"] = {"refused": str(nxt_refused)}
        out["prefix"] = False
    out["next_ok"] = bool(out["next"] and out["next"].get("status") == "success"
                          and not out["next"].get("degraded"))
    out["phase_hit"] = _phase_hit(row, at, stop)
    return out


def _judge(row: Row, out: dict) -> dict:
    stop, refusal = out.get("stop"), out.get("refusal")
    evidence = bool(stop and (stop.get("storage_rebuilt") or stop.get("storage_faults"))) \
        or (row.fault == "state_dir_deleted" and row.phase == "before" and out["daemon_log_recreated"])
    out["got"] = _classify(stop, out["refusal_code"], evidence)
    checks = {
        "outcome": out["got"] == row.outcome,
        "phase_hit": out["phase_hit"],
        "lost_0": out["lost"] == 0,
        "prefix": out["prefix"],
        "alive": out["alive"],
        "next_ok": out["next_ok"],
    }
    if row.outcome == REFUSED:
        checks["names_dir_and_errno"] = bool(refusal and "storage:" in refusal and row.code in refusal
                                             and str(Path(out["status_during"]["state_dir"])) in refusal)
        checks["no_ghost_run"] = out["left_a_run"] is False
    if row.outcome == FAILED:
        reason = stop["reason"] if stop else ""
        checks["reason_names_storage_and_errno"] = reason.startswith("storage:") and row.code in reason
    if row.outcome == DEGRADED:
        checks["degraded_names_errno"] = bool(stop and row.code in stop.get("degraded", ""))
        checks["logged"] = any("results not written" in w for w in out["warnings"])
    if row.outcome == RECOVERED:
        checks["logged"] = any("re-created" in w for w in out["warnings"]) or out["daemon_log_recreated"]
    if row.persistent:
        checks["refused_during_fault"] = out["refused_during_fault"]
        problem = (out.get("status_during") or {}).get("problem") or out["status_problem_seen"] or ""
        checks["status_names_errno"] = row.code in problem
    if "background_same" in out:
        checks["background_same"] = out["background_same"]
    if "plan_restored" in out:
        checks["plan_restored"] = out["plan_restored"]
    out["checks"] = checks
    out["held"] = all(checks.values())
    return out


# ------------------------------------------------------------------ the report


def _yes(v: object) -> str:
    return "yes" if v else "NO"


def table(results: list[dict]) -> str:
    head = (f"{'fault':<18} {'phase':<10} {'expected':<9} {'got':<10} {'delivered':>9} {'readable':>8} "
            f"{'lost':>4} {'alive':<5} {'next ok':<7} {'held':<4}")
    lines = [head, "-" * len(head)]
    for r in results:
        if r.get("skipped"):
            lines.append(f"{r['fault']:<18} {r['phase']:<10} {r['expected']:<9} skipped: {r['skipped']}")
            continue
        lines.append(f"{r['fault']:<18} {r['phase']:<10} {r['expected']:<9} {r['got']:<10} "
                     f"{r['delivered']:>9} {r['readable']:>8} {r['lost']:>4} {_yes(r['alive']):<5} "
                     f"{_yes(r['next_ok']):<7} {_yes(r['held']):<4}")
        if not r["held"]:
            lines.append("    failed checks: " + ", ".join(k for k, v in r["checks"].items() if not v))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", nargs="*", help="row ids (fault@phase); default: every row")
    ap.add_argument("--json", action="store_true", help="also print each row's dict")
    a = ap.parse_args(argv)
    by_id = {r.id: r for r in ROWS}
    unknown = [r for r in a.rows if r not in by_id]
    if unknown:
        ap.error(f"unknown rows {unknown}; known: {sorted(by_id)}")
    results = [run_row(by_id[r]) for r in (a.rows or by_id)]
    print(table(results))
    if a.json:
        for r in results:
            print(json.dumps(r, default=str, sort_keys=True))
    ran = [r for r in results if not r.get("skipped")]
    summary = {"rows": len(ran), "held": sum(bool(r["held"]) for r in ran),
               "samples_lost": sum(r["lost"] for r in ran), "skipped": len(results) - len(ran)}
    print(json.dumps(summary))
    return 0 if summary["held"] == summary["rows"] else 1


if __name__ == "__main__":
    sys.exit(main())
