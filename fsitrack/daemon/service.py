"""The service the daemon serves: configuration, devices, runs and storage behind one object.

:class:`Service` implements the daemon's ``ServiceHandlers``: ``status``,
``devices``, ``run_start``/``run_stop``/``run_abort``, ``runs_list``,
``runs_get``, ``snapshot``, ``shutdown``, and the extra method ``sim.fault``
(a device fault armed for the next run, when every device is simulated; see
:mod:`fsitrack.sim.faults`).  At start-up it closes any run left open by a crash
as ``interrupted`` and probes the devices; a missing device shows in ``status``
and makes ``run.start`` fail with the reason, but never keeps the service from
starting.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from fsitrack import __version__
from fsitrack.acquire.manager import RunManager
from fsitrack.acquire.rigs import rig_factory, sim_faults
from fsitrack.config import ServiceConfig
from fsitrack.config.request import RunRequest
from fsitrack.daemon.errors import to_rpc_error
from fsitrack.daemon.rpc import Encoded, resolve_gid
from fsitrack.errors import FsitrackError, NoRun, RunIdError, RunNotFoundError, StorageError
from fsitrack.io.atomic import Share
from fsitrack.io.jsonable import jsonable
from fsitrack.store.store import RunStore

log = logging.getLogger(__name__)


class Service:
    """The daemon's handlers over one configuration."""

    def __init__(self, cfg: ServiceConfig, *, cache_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.state_dir = Path(cfg.state_dir).expanduser()
        self.store = RunStore(self.state_dir, share=_share_of(cfg))
        self.store.share_dirs()
        self.recovered = self.store.recover_interrupted()
        self._broadcast = lambda event: None
        self._devices: dict[str, Any] = {}
        self._rig_error: str | None = None
        #: sim.fault: a fault armed for the next run's bench (every device simulated only)
        self.faults = None
        try:
            factory = run_factory = rig_factory(cfg)
            self.faults = sim_faults(cfg)
            if self.faults is not None:  # runs open their rigs through it; probes do not
                run_factory = rig_factory(cfg, on_bench=self.faults.on_bench, on_rig=self.faults.on_rig)
        except ValueError as e:
            factory = run_factory = None
            self._rig_error = str(e)
        o = cfg.optics
        self._bench_full_entry: float | None = None
        if factory is not None:
            from fsitrack.acquire.rigs import bench_full_entry_volts

            self._bench_full_entry = bench_full_entry_volts(cfg)
        self.manager = RunManager(
            run_factory if run_factory is not None else _refuse_rig(self._rig_error), self.store,
            (o.M, o.N, o.upsample), cache_dir=cache_dir or self.state_dir / "plans",
            broadcast=self._run_event,
            config_snapshot=jsonable(cfg.model_dump(mode="json")),
            full_entry=self.full_entry_volts,
            calibration=self.calibration_record,
        )
        self._factory = factory
        self._probe_lock = threading.Lock()
        # the current snapshot's encodings (images or not), made once and shared by every caller
        self._snap_lock = threading.Lock()
        self._snap_cache: tuple[Any, dict[tuple[bool, str], Encoded]] = (None, {})
        self._snap_stats = {"snapshots": 0, "encodes": 0, "served": 0}
        self._cal_cache: tuple[tuple[str, int | None], dict] | None = None
        #: a run and a calibration never hold the rig at once (a real device admits one owner)

    # --- daemon hooks ---------------------------------------------------
    def set_broadcast(self, fn) -> None:
        self._broadcast = fn

    def _run_event(self, event: dict) -> None:
        if self.faults is not None:
            self.faults.observe(event)  # an armed fault follows the run's phases
        self._broadcast(event)

    def extra_methods(self) -> dict:
        return {"sim.fault": self.sim_fault, "level": self.level,
                "runs.reconstruct": self.runs_reconstruct, "calibrate": self.calibrate}

    def probe(self) -> dict:
        """Open each device once and say what answered (never raises).

        While a run holds the rig the devices are not opened a second time (a real DMD, DAQ or
        serial port admits one owner): the last probe's answer is returned, marked ``in_use_by``."""
        if self.manager.state.value != "idle" or self.manager.lease_holder is not None:
            run_id = self.manager.run_id if self.manager.state.value != "idle" else \
                self.manager.lease_holder
            return {k: {**v, "in_use_by": run_id} for k, v in self._devices.items()}
        with self._probe_lock:
            kinds = {k: getattr(self.cfg.devices, k).kind for k in ("dmd", "daq", "stage")}
            if self._factory is None:
                self._devices = {k: {"kind": v, "ok": False, "error": self._rig_error}
                                 for k, v in kinds.items()}
                return self._devices
            try:
                with self._factory() as rig:
                    info = rig.dmd.identify()
                    pos = rig.stage.position_mm()
                self._devices = {
                    "dmd": {"kind": kinds["dmd"], "ok": True, "identity": jsonable(info)},
                    "daq": {"kind": kinds["daq"], "ok": True,
                            "channel": self.cfg.devices.daq.physical_channel,
                            "sync_line": self.cfg.devices.daq.sync_line},
                    "stage": {"kind": kinds["stage"], "ok": True, "position_mm": pos},
                }
            except Exception as e:  # a missing device is reported, never fatal
                device = getattr(e, "device", "rig")
                self._devices = {k: {"kind": v, "ok": k != device, "error": None}
                                 for k, v in kinds.items()}
                self._devices.setdefault(device, {"kind": "?", "ok": False})
                self._devices[device].update(ok=False, error=f"{type(e).__name__}: {e}")
            return self._devices

    # --- methods ------------------------------------------------------------
    def status(self) -> dict:
        snap = self.manager.snapshot()
        return {
            "version": __version__,
            "state": self.manager.state.value,
            "run_id": self.manager.run_id,
            "frames_done": snap.frames_done,
            "frames_total": snap.frames_total,
            "rate_hz": snap.rate_hz,
            "position_px": [snap.x_px, snap.y_px] if snap.x_px is not None else None,
            "devices_ok": all(d.get("ok") for d in self._devices.values()) if self._devices else None,
            "devices": self._devices,
            "last_result": self.manager.last_result,
            "state_dir": str(self.state_dir),
            "recovered_at_start": self.recovered,
            "storage": self.store.health(),
            "snapshot": self.snapshot_stats(),
            "calibration": self.calibration_scale(),
        }

    def calibration_scale(self) -> dict:
        """The image scale the stored calibration gives (``mm_per_px``, its ``path`` and ``time``),
        or ``mm_per_px`` None and ``why`` (no file, a damaged one); read again only when the
        file changes, so a polled ``status`` stays cheap.  ``nominal_mm_per_px`` is the config's
        ``optics.mm_per_px`` (what the optics were designed for, not measured)."""
        from fsitrack.io.calibration import calibration_path, image_scale, load_calibration

        path = Path(calibration_path(self.cfg))
        try:
            key = (str(path), path.stat().st_mtime_ns)
        except OSError:
            key = (str(path), None)
        cached = self._cal_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        out: dict[str, Any] = {"mm_per_px": None, "path": str(path), "time": None, "why": None,
                               "nominal_mm_per_px": self.cfg.optics.mm_per_px}
        if key[1] is None:
            out["why"] = f"uncalibrated, no {path.name}"
        else:
            try:
                cal = load_calibration(path)
                out.update(mm_per_px=float(cal.mm_per_px), time=cal.time)
            except Exception as e:  # a damaged file: pixels, and why
                out["why"] = f"calibration {path.name}: {type(e).__name__}: {e}"
        # the scale the pictures use (:func:`~fsitrack.io.calibration.image_scale`: the calibration,
        # else the simulated bench's optics, else nominal, its source said), for the live view
        out["image_scale"] = ({"mm_per_px": out["mm_per_px"], "source": f"calibration {path}"}
                              if out["mm_per_px"] is not None else image_scale(self.manager.config_snapshot))
        self._cal_cache = (key, out)
        return out

    def calibration_record(self) -> dict:
        """The manifest's ``calibration`` section: the file, its digest and values
        (:func:`fsitrack.io.calibration.calibration_record`), and ``truth_mapping``, where a run's
        stage truth (mm -> FOV px) comes from: the calibration on real optics, the simulated
        bench's own mapping on simulated optics."""
        from fsitrack.acquire.rigs import all_simulated
        from fsitrack.io.calibration import calibration_path, calibration_record

        doc = calibration_record(calibration_path(self.cfg))
        if self.cfg.devices.dmd.kind == "sim":
            doc["truth_mapping"] = "simulated bench" + (" (all devices simulated)" if all_simulated(self.cfg)
                                                        else " (real stage)")
        else:
            doc["truth_mapping"] = "calibration" if doc.get("valid") else None
        return doc

    def snapshot_stats(self) -> dict:
        """``computed``: snapshots the run manager computed (one reconstruction each);
        ``snapshots``: distinct snapshots served; ``encodes``: encodings made (at most one per
        snapshot and variant, images or not); ``served``: ``snapshot`` answers given."""
        with self._snap_lock:
            return {"computed": self.manager.snapshots_computed, "seq": self.manager.snapshot().seq,
                    **self._snap_stats}

    def devices(self) -> dict:
        return self.probe()

    # --- level -------------------------------------------------------------
    @property
    def level_path(self) -> Path:
        """The newest ``level`` measurement (``<state_dir>/level.json``)."""
        return self.state_dir / "level.json"

    def full_entry_volts(self) -> float | None:
        """What a ``full`` threshold is a fraction of: the newest ``level`` measured with the object
        in view, else the simulated bench's own figure, else ``None``."""
        import json

        try:
            doc = json.loads(self.level_path.read_text())
            v = doc.get("full_entry_v")
            if isinstance(v, int | float) and v == v and abs(v) > 0:
                return float(v)
        except (OSError, ValueError, AttributeError):  # none stored, or damaged: the next source
            pass
        return self._bench_full_entry

    def level(self, in_view_mm: float | None = None, background_mm: float | None = None,
              seconds: float = 0.1) -> dict:
        """The photodiode level with the constant pattern (``fsitrack level``): background, noise
        sigma, the level with the object in view (at ``in_view_mm``, or where the rig knows the
        object is in view) and the thresholds it suggests (:mod:`fsitrack.acquire.level`).

        Takes the devices through the run manager's one rig lease: refused (``RUN_IN_PROGRESS``)
        while a run holds them.  A measurement with the object in view is stored as
        ``level.json`` and gives later ``full`` thresholds their scale."""
        import math

        from fsitrack.acquire.level import measure_level
        from fsitrack.daemon.rpc import DEVICE_UNAVAILABLE, InvalidParams, RpcError
        from fsitrack.io.results import write_json

        for name, v in (("in_view_mm", in_view_mm), ("background_mm", background_mm)):
            if v is not None and not math.isfinite(v):
                raise InvalidParams(f"level: {name} must be a finite stage position in mm", param=name)
        if not (0.001 <= seconds <= 10.0):
            raise InvalidParams(f"level: seconds {seconds:g} must be within 0.001 .. 10", param="seconds")
        if self._factory is None:
            raise RpcError(DEVICE_UNAVAILABLE, self._rig_error, {"device": "rig"})
        try:
            with self.manager.rig_lease("a level measurement"), self._factory() as rig:
                doc = measure_level(rig, seconds=seconds, background_mm=background_mm,
                                    in_view_mm=in_view_mm)
        except Exception as e:  # a run holding the rig, a device error naming the device
            err = to_rpc_error(e)
            if err is None:
                raise
            raise err from e
        doc["full_entry_source"] = "measured" if doc.get("full_entry_v") is not None else None
        if doc.get("full_entry_v") is not None:
            write_json(self.level_path, doc)
        elif self._bench_full_entry is not None:
            doc["full_entry_source"] = "the simulated bench"
        doc["full_entry_used_v"] = self.full_entry_volts()
        return jsonable(doc)

    def request_from(self, params: dict) -> RunRequest:
        """Run defaults from the configuration, overridden by ``run.start``'s parameters, validated
        (:meth:`RunRequest.merged`: a bad field is refused naming it, before anything is built)."""
        mode = params.get("mode") if isinstance(params.get("mode"), str) else None
        return RunRequest.merged(self.cfg.run_defaults.request_base(mode), params)

    def run_start(self, params: dict) -> dict:
        from fsitrack.daemon.rpc import DEVICE_UNAVAILABLE, RpcError

        if self._factory is None:
            raise RpcError(DEVICE_UNAVAILABLE, self._rig_error, {"device": "rig"})
        try:
            req = self.request_from(dict(params or {}))
            run_id = self.manager.start(req)  # refused while the rig's lease is held (a calibration)
        except FsitrackError as e:
            raise to_rpc_error(e) from e
        return {"run_id": run_id, "mode": req.mode, "frames": req.frames}

    def run_stop(self) -> dict:
        return self._control("stop")

    def run_abort(self) -> dict:
        return self._control("abort")

    def _control(self, what: str) -> dict:
        if self.manager.state.value == "idle":
            raise to_rpc_error(NoRun("no run in progress"))
        getattr(self.manager, what)()
        return {"stopping" if what == "stop" else "aborting": self.manager.run_id}

    def runs_list(self) -> list[dict]:
        return [jsonable(r)
                for r in self.store.list_runs()]

    def runs_get(self, run_id: str) -> dict:
        from fsitrack.daemon.rpc import NOT_FOUND, RpcError

        try:
            info = self.store.get(run_id)
        except (RunNotFoundError, RunIdError) as e:  # a malformed id names no run either
            raise RpcError(NOT_FOUND, str(e), {"run_id": run_id}) from e
        return jsonable(info)

    def calibrate(self, range_mm: list | None = None, positions: int = 8, frames: int = 4,
                  dark_patterns: int = 2000, min_snr: float = 5.0) -> dict:
        """``calibrate``: measure stage mm -> FOV px and the dark level on the daemon's own rig
        (:func:`fsitrack.acquire.calibrate.calibrate`) and store it where the config says
        (``calibration.path``, else ``<state_dir>/calibration.json``, 0640 in the group); the
        daemon holds the devices, so ``fsitrack calibrate`` asks it rather than open them a
        second time.  Refused while a run holds the rig, and a run while it calibrates."""
        import math

        from fsitrack.acquire.calibrate import calibrate
        from fsitrack.daemon.rpc import DEVICE_UNAVAILABLE, InvalidParams, RpcError
        from fsitrack.drivers.errors import DeviceError
        from fsitrack.errors import MeasurementError, RunInProgress
        from fsitrack.io.calibration import calibration_path, save_calibration

        if self._factory is None:
            raise RpcError(DEVICE_UNAVAILABLE, self._rig_error, {"device": "rig"})
        def number(v) -> bool:
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

        if range_mm is not None and not (isinstance(range_mm, list | tuple) and len(range_mm) == 2
                                         and all(number(v) for v in range_mm)):
            raise InvalidParams("calibrate: range_mm must be [a, b] in mm", param="range_mm")
        for name, v in (("positions", positions), ("frames", frames), ("dark_patterns", dark_patterns)):
            if not isinstance(v, int) or isinstance(v, bool):
                raise InvalidParams(f"calibrate: {name} must be a whole number", param=name)
        if not number(min_snr):
            raise InvalidParams("calibrate: min_snr must be a number", param="min_snr")
        try:
            with self.manager.rig_lease("a calibration"):  # refused while a run (or level) holds the rig
                log.info("calibrate: started (range %s mm, %d positions)", range_mm, positions)
                cal = calibrate(self.cfg, range_mm=tuple(range_mm) if range_mm is not None else None,
                                positions=positions, frames=frames, dark_patterns=dark_patterns,
                                min_snr=float(min_snr), config_name="daemon", open_rig=self._factory,
                                progress=lambda what: self._broadcast(
                                    {"kind": "progress", "what": "calibrate", "step": what}))
                path = save_calibration(cal, calibration_path(self.cfg), share=self.store.share)
        except RunInProgress as e:
            raise to_rpc_error(e) from e
        except ValueError as e:
            raise InvalidParams(f"calibrate: {e}") from e
        except DeviceError as e:
            raise to_rpc_error(e) from e
        except MeasurementError as e:  # a calibration that could not be measured: why, and where
            raise RpcError(DEVICE_UNAVAILABLE, str(e), {"device": e.device or "rig"}) from e
        except OSError as e:
            raise to_rpc_error(StorageError.wrap(e, calibration_path(self.cfg), "writing the calibration")) \
                from e
        self._cal_cache = None
        log.info("calibrate: stored in %s (%.5f mm/px)", path, cal.mm_per_px)
        return jsonable({**cal.to_json(), "path": str(path)})

    def runs_reconstruct(self, run_id: str, correct: bool = True) -> dict:
        """``runs.reconstruct``: rebuild a stored run's results from its raw data into a new results
        version inside the run, written by the daemon (the run directory's owner), in the group's
        modes: what ``fsitrack reconstruct RUN`` asks, since a group member reads runs but may not
        write into them.  The run in progress is refused (its results are still to come)."""
        from fsitrack.daemon.rpc import NOT_FOUND, RUN_IN_PROGRESS, InvalidParams, RpcError
        from fsitrack.io.offline import reconstruct_stored

        if not isinstance(correct, bool):
            raise InvalidParams("runs.reconstruct: correct must be true or false", param="correct")
        try:
            info = self.store.get(run_id)
        except (RunNotFoundError, RunIdError) as e:
            raise RpcError(NOT_FOUND, str(e), {"run_id": run_id}) from e
        if info.run_id == self.manager.run_id and self.manager.state.value != "idle":
            raise RpcError(RUN_IN_PROGRESS, f"run {run_id} is in progress: reconstruct it once it ends",
                           {"run_id": run_id})
        try:
            outdir, summary = reconstruct_stored(info.path, correct=correct, share=self.store.share)
        except OSError as e:  # a disk that refuses: the storage error, naming the directory
            raise to_rpc_error(StorageError.wrap(e, info.path, "writing the results")) from e
        except FsitrackError as e:
            err = to_rpc_error(e)
            if err is None:
                raise
            raise err from e
        log.info("run %s reconstructed into %s", run_id, outdir)
        return jsonable({"run_id": run_id, "out": str(outdir), **summary})

    def snapshot(self, images: bool = False, encoding: str = "json") -> Encoded:
        """The live snapshot (``Snapshot.to_json``), encoded once per snapshot and variant and
        the same bytes answered to every caller until the next one is published: a hundred
        viewers cost a hundred sends, not a hundred encodings (``Encoded.value()`` decodes).

        ``encoding`` (with ``images``): ``"json"`` (default) nested lists of floats;
        ``"f32"`` each image as ``{"dtype": "<f4", "shape": [rows, cols], "b64": ...}``,
        little-endian float32 in C order, base64 (about a seventh of the JSON's bytes, and no
        float formatting or parsing: what the live view asks for)."""
        from .rpc import InvalidParams

        if encoding not in SNAPSHOT_ENCODINGS:
            raise InvalidParams(f"snapshot: encoding {encoding!r} is not one of {list(SNAPSHOT_ENCODINGS)}",
                                param="encoding")
        snap = self.manager.snapshot()
        variant = (images, encoding if images else "json")
        with self._snap_lock:  # a caller arriving during the encoding waits for it, then shares it
            if self._snap_cache[0] is not snap:
                self._snap_cache = (snap, {})
                self._snap_stats["snapshots"] += 1
            enc = self._snap_cache[1].get(variant)
            if enc is None:
                enc = self._snap_cache[1][variant] = Encoded.of(_snapshot_doc(snap, *variant))
                self._snap_stats["encodes"] += 1
            self._snap_stats["served"] += 1
        return enc

    def sim_fault(self, fault: str | None = None, phase: str | None = None, clear: bool = False) -> dict:
        """Arm a device fault for the next run, on the simulated bench only (``sim.fault``).

        No parameters: what can be armed (and what cannot, why), what is armed, and what
        the last faulted run saw.  ``fault`` + ``phase``: arm it, one-shot, for the next run
        (replacing an armed one).  ``clear``: disarm."""
        from fsitrack.daemon.rpc import METHOD_NOT_FOUND, InvalidParams, RpcError

        if self.faults is None:
            d = self.cfg.devices
            raise RpcError(METHOD_NOT_FOUND,
                           f"sim.fault needs every device simulated; this daemon has dmd={d.dmd.kind}, "
                           f"daq={d.daq.kind}, stage={d.stage.kind}", {"method": "sim.fault"})
        if clear:
            self.faults.clear()
        if fault is not None or phase is not None:
            if fault is None or phase is None:
                raise InvalidParams("sim.fault: give both fault and phase",
                                    param="phase" if phase is None else "fault")
            try:
                self.faults.arm(fault, phase)
            except ValueError as e:  # names what can be armed, or why this pair cannot occur
                known = {f["fault"] for f in self.faults.describe()["faults"]}
                raise InvalidParams(f"sim.fault: {e}", param="fault" if fault not in known else "phase") \
                    from None
        return self.faults.describe()

    def shutdown(self) -> dict:
        self.manager.stop()
        self.manager.wait(30.0)
        left = self.store.retry_pending(timeout=5.0)  # a deferred close: one last try
        for w in self.store.pending():
            log.error("run %s: stopping with %d samples (%d bytes) held in memory and stop.json not "
                      "written (%s): they are lost; the run will be closed as interrupted at the next "
                      "start", w.run_id, w.held_samples, w.held_bytes, w.error)
        return {"ok": True, "storage_pending": left}


#: ``snapshot``'s image encodings
SNAPSHOT_ENCODINGS = ("json", "f32")


def _snapshot_doc(snap, images: bool, encoding: str) -> dict:
    if encoding == "json" or snap.image is None:
        return snap.to_json(with_images=images)
    import base64

    import numpy as np

    doc = snap.to_json(with_images=False)
    for name in ("image", "edges"):
        a = np.ascontiguousarray(getattr(snap, name), dtype="<f4")
        doc[name] = {"dtype": "<f4", "shape": list(a.shape), "b64": base64.b64encode(a.data).decode("ascii")}
    return doc


def _share_of(cfg: ServiceConfig) -> Share:
    """Run files 0640 and run directories 2750 in the socket's group (``[socket] group``; none:
    the daemon's own group): whoever may command the rig reads its runs."""
    group = cfg.socket.group
    if group is None:
        return Share()
    try:
        return Share(gid=resolve_gid(group))
    except ValueError as e:  # the socket's bind refuses it too, naming the group
        log.warning("runs keep the daemon's group: %s", e)
        return Share()


def _refuse_rig(reason: str | None):
    def open_rig():
        raise RuntimeError(reason or "no rig")

    return open_rig

