"""The view's one subscription to the daemon: events in, snapshots and results out.

:class:`DaemonFeed` runs on its own thread with the daemon's synchronous
:class:`~fsitrack.daemon.client.Client`: it subscribes once, and for every frames-progress
event (the daemon sends one right after it publishes a snapshot, ten a second while a run
acquires) asks for that snapshot with its images as base64 float32 (``encoding="f32"``), then
hands a :class:`Message` to ``publish`` (the server fans it out). When a run closes it reads
the run's results from disk (image, edges, trajectory, truth, summary) so they stay on screen.
When the daemon goes away it says so and reconnects every ``retry_s`` seconds.

Nothing here can slow the acquisition: the daemon's broadcast never blocks on a subscriber,
a snapshot is encoded once however many ask, and ``publish`` only appends to bounded queues.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fsitrack.daemon.client import Client, DaemonNotRunning, RpcError
from fsitrack.io.results import read_trajectory_csv
from fsitrack.io.runformat import TRUTH, read_truth_file

from .frames import Frame, encode, from_b64

log = logging.getLogger(__name__)

#: run files the page links to (results/ and the run directory's own), when they exist
RESULT_FILES = ("panel.png", "image.png", "edges.png", "trajectory.png", "image.npy", "edges.npy",
                "trajectory.csv", "summary.json")
RUN_FILES = ("manifest.json", "stop.json", "events.jsonl", "stage.csv", "truth.csv")


@dataclass(frozen=True)
class Message:
    """One message for every browser: ``text`` (a JSON document) or ``binary`` (a frame).

    ``slot`` names what a newly connected browser is sent first (the newest message of each
    slot, in :data:`REPLAY_ORDER`); ``None``: not replayed.  ``live`` False: kept for the
    replay only, not sent to the browsers already connected."""

    text: str | None = None
    binary: bytes | None = None
    slot: str | None = None
    live: bool = True

    @classmethod
    def doc(cls, doc: dict, slot: str | None = None, live: bool = True) -> Message:
        """``doc`` as JSON text, a NaN or infinity anywhere in it as null (JSON has neither)."""
        return cls(text=json.dumps(_finite(doc), separators=(",", ":"), allow_nan=False, default=_plain),
                   slot=slot, live=live)


REPLAY_ORDER = ("daemon", "status", "trajectory", "image", "edges", "snapshot", "result",
                "final_image", "final_edges")


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(v: Any) -> Any:
    """JSON has no NaN: a NaN or infinity becomes null."""
    if isinstance(v, float | np.floating) and not np.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


class DaemonFeed:
    """Follow the daemon on ``socket_path``; every message goes to ``publish`` (any thread)."""

    def __init__(self, socket_path: str, publish: Callable[[Message], None], *, retry_s: float = 0.5,
                 timeout_s: float = 10.0) -> None:
        self.socket_path = str(socket_path)
        self.publish = publish
        self.retry_s = retry_s
        self.timeout_s = timeout_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="view-feed", daemon=True)
        self.up: bool | None = None
        self.last_error: str | None = None
        self.stats = {"connects": 0, "events": 0, "snapshots": 0, "snapshot_repeats": 0, "snapshot_errors": 0}
        self._last_seq = 0
        self._traj: dict[str, Any] = {"run_id": None, "points": []}
        self.calibration: dict | None = None

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout)

    # ------------------------------------------------------------ the loop
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                with Client(self.socket_path, timeout=self.timeout_s) as c:
                    status = c.call("status")
                    c.call("subscribe")
                    self.stats["connects"] += 1
                    self._set_up(True, None)
                    self._on_status(c, status, first=True)
                    self._follow(c)
                    raise ConnectionError("the daemon closed the connection")
            except (DaemonNotRunning, ConnectionError, OSError, TimeoutError, RpcError) as e:
                self._set_up(False, f"{type(e).__name__}: {e}")
            except Exception as e:  # a bug here must not end the view: say it, retry
                log.exception("view feed")
                self._set_up(False, f"{type(e).__name__}: {e}")
            self._stop.wait(self.retry_s)

    def _set_up(self, up: bool, error: str | None) -> None:
        if up == self.up and error == self.last_error:
            return
        self.up, self.last_error = up, error
        self.publish(Message.doc({"type": "daemon", "up": up, "error": error,
                                  "socket": self.socket_path, "t": time.time()}, slot="daemon"))

    def _follow(self, c: Client) -> None:
        while not self._stop.is_set():
            try:
                for ev in c.events(timeout=1.0):
                    self.stats["events"] += 1
                    self._on_event(c, ev)
                    if self._stop.is_set():
                        return
                return  # the daemon closed the connection
            except TimeoutError:  # quiet daemon: look at the stop flag, go on waiting
                continue

    def _on_event(self, c: Client, ev: dict) -> None:
        kind = ev.get("kind")
        self.publish(Message.doc({"type": "event", "event": _finite(ev)}))
        if kind == "progress" and ev.get("what") == "frames":
            self._snapshot(c)
        elif kind == "state":
            if ev.get("to") == "acquiring":
                self._new_run(ev.get("run_id"))
            self._on_status(c, c.call("status"))
        elif kind == "run_closed":
            self._result(c, ev)

    # ------------------------------------------------------------ snapshots
    def _new_run(self, run_id: str | None) -> None:
        self._traj = {"run_id": run_id, "points": []}
        # the previous run's results are no longer what a newly connected browser should see
        self.publish(Message.doc({"type": "run_started", "run_id": run_id}, slot="result"))
        for slot in ("final_image", "final_edges"):
            self.publish(Message(slot=slot, live=False))  # an empty message clears its slot
        self.publish(Message.doc({"type": "trajectory", **self._traj}, slot="trajectory"))

    def _on_status(self, c: Client, status: dict, first: bool = False) -> None:
        self.calibration = status.get("calibration")  # the daemon's: None from an older daemon
        self.publish(Message.doc({"type": "status", "status": _finite(status)}, slot="status"))
        if first:
            if status.get("state") not in ("idle", None) and status.get("run_id"):
                self._new_run(status["run_id"])
                self._snapshot(c)
            last = status.get("last_result")
            if last and last.get("run_id"):
                self._result(c, {"kind": "run_closed", **last})

    def _snapshot(self, c: Client) -> None:
        try:
            snap = c.call("snapshot", images=True, encoding="f32")
        except RpcError as e:
            self.stats["snapshot_errors"] += 1
            self.last_error = f"snapshot: {e}"
            return
        self.stats["snapshots"] += 1
        seq = int(snap.get("seq") or 0)
        if seq and seq == self._last_seq:  # a progress event without a new snapshot: nothing to send
            self.stats["snapshot_repeats"] += 1
            return
        self._last_seq = seq
        image, edges = snap.pop("image", None), snap.pop("edges", None)
        run_id = snap.get("run_id")
        if run_id != self._traj["run_id"] and run_id is not None:
            self._new_run(run_id)
        n = int(snap.get("frames_done") or 0)
        if snap.get("dx_px") is not None and n:
            pts = self._traj["points"]
            if not pts or pts[-1][0] != n - 1:
                pts.append([n - 1, snap["x_px"], snap["y_px"], snap["dx_px"], snap["dy_px"]])
        self.publish(Message.doc({"type": "snapshot", "snapshot": _finite(snap),
                                  "trajectory_points": len(self._traj["points"])}, slot="snapshot"))
        # the trajectory so far, for a browser that connects now (one already connected builds
        # it from the snapshots)
        self.publish(Message.doc({"type": "trajectory", **self._traj}, slot="trajectory", live=False))
        t = float(snap.get("t") or 0.0)
        for kind, doc in (("image", image), ("edges", edges)):
            if doc is not None:
                px = from_b64(doc)
                self.publish(Message(binary=encode(Frame(kind, seq, n, t, px)), slot=kind))

    # ------------------------------------------------------------ results
    def _result(self, c: Client, closed: dict) -> None:
        run_id = closed.get("run_id")
        doc: dict[str, Any] = {"type": "result", "run_id": run_id, "closed": _finite(closed),
                               "files": [], "summary": None, "trajectory": None, "truth": None,
                               "calibration": None, "missing": []}
        frames = []
        try:
            info = c.call("runs.get", run_id=run_id)
        except RpcError as e:
            doc["missing"].append(f"runs.get: {e}")
            info = None
        if info is not None:
            doc.update(run_files(info))
            path = Path(info.get("path") or "")
            res = path / "results"
            doc["calibration"] = self.calibration
            doc["summary"] = read_doc(res / "summary.json", doc["missing"])
            doc["stop"] = _finite(info.get("stop"))
            doc["trajectory"] = _columns(read_trajectory_csv, res / "trajectory.csv", doc["missing"])
            doc["truth"] = _columns(read_truth_file, path / TRUTH, doc["missing"])
            n = int((doc["summary"] or {}).get("frames_reconstructed") or 0)
            for kind, name in (("final_image", "image.npy"), ("final_edges", "edges.npy")):
                f = res / name
                if f.exists():
                    try:
                        px = np.load(f, allow_pickle=False)
                        frame = Frame(kind, 0, n, f.stat().st_mtime, px)
                        frames.append(Message(binary=encode(frame), slot=kind))
                    except (OSError, ValueError) as e:
                        doc["missing"].append(f"{name}: {e}")
        self.publish(Message.doc(_finite(doc), slot="result"))
        for m in frames:
            self.publish(m)


def run_files(info: dict) -> dict:
    """Which of a run's files exist (names relative to the run directory), and where its HDF5
    export is served."""
    path = Path(info.get("path") or "")
    have = [f"results/{n}" for n in RESULT_FILES if (path / "results" / n).is_file()]
    have += [n for n in RUN_FILES if (path / n).is_file()]
    return {"files": have, "path": str(path), "export": export_url(info.get("run_id"))}


def export_url(run_id: str | None) -> str | None:
    """The view's route to a run's HDF5 export (``fsitrack export RUN``'s file, made on request)."""
    return f"/runs/{run_id}/export.h5" if run_id else None


def read_doc(p: Path, missing: list | None) -> dict | None:
    try:
        return _finite(json.loads(p.read_text()))
    except (OSError, ValueError) as e:
        if missing is not None:
            missing.append(f"{p.name}: {type(e).__name__}: {e}")
        return None


def _columns(read, p: Path, missing: list) -> dict | None:
    """A run's CSV through its reader (fsitrack.io) as ``{column: [values]}``; None when the
    file is absent (or damaged: then ``missing`` says why)."""
    try:
        cols = read(p)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:  # CorruptRunError is a ValueError
        missing.append(f"{p.name}: {type(e).__name__}: {e}")
        return None
    return None if cols is None else {k: [float(v) for v in a] for k, a in cols.items()}
