"""The fault matrix through the daemon's socket: each device fault at each phase it can reach.

One daemon child process (``fsitrack daemon``, the shipped sim config with its FOV
shrunk to 32 x 32, or 128 x 128 with ``--full``) serves every row.  Per row, over the
socket: the fault is armed (``sim.fault {fault, phase}``, see ``fsitrack.sim.faults``),
``run.start``, ``status`` polled until the run has closed (every poll must be
answered), the closing result read (``status.last_result``, ``runs.get``); from the
state dir: the samples (``RunStore.read_samples``) against what the run accepted
(stop.json ``samples_accepted``) and wrote (``samples_written``), and
``fsitrack reconstruct RUN`` on them; then the same request again, healthy, which
must succeed.  Printed per row: fault, phase, runs, status as expected, samples
lost, daemon alive, next run ok.  Last line: one JSON object
``{"rows", "held", "samples_lost"}``.

    python bench/reliability.py            # 32 x 32 FOV
    python bench/reliability.py --full     # 128 x 128 FOV (adds the DAQ overflow while acquiring)
    python bench/reliability.py --kills 50 # also the SIGKILL series through the daemon
    python bench/reliability.py --no-storage  # device rows only (the storage rows take ~8 min)

``tests/reliability/test_faults_daemon.py`` runs the same rows through one daemon;
``tests/reliability/test_faults_matrix.py`` runs them in-process (``run_row_inprocess``,
the same fault arming without the daemon).  Rows are generic: a row's ``kind`` picks
who arms its fault (``ARMERS``), so other kinds of fault (storage: disk full, a state
dir deleted or read-only) can join the same table with an armer of their own.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT / "tests", ROOT / "tests" / "reliability"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from fsitrack.sim.bench import Bench  # noqa: E402
from fsitrack.store.store import RunStore  # noqa: E402

RECOVERED, DEGRADED, FAILED = "recovered", "degraded", "failed"
WAIT = 180.0  # failure guard for one run, not a threshold
FRAMES = 200


@dataclass(frozen=True)
class Row:
    fault: str
    phase: str        # before | upload | armed | acquiring | finishing
    outcome: str      # recovered | degraded | failed
    device: str = ""  # failed: the reason starts with "<device>:"; degraded: the flag names it
    cause: str = ""   # a word of the cause the reason names (case-insensitive)
    request: str = "track"  # which run (requests()): track (no stage), stage (+ a stage pass), monitor, long,
    #                         refill (a display order longer than the module's memory: FLUT refill)
    kind: str = "device"    # who arms the fault: ARMERS[kind]
    full_only: bool = False  # only at 128 x 128 (a plan longer than the DAQ's 2 s buffer)
    small_only: bool = False  # only at 32 x 32 (where write_config gives the module 4,096 pictures)

    @property
    def id(self) -> str:
        return f"{self.fault}@{self.phase}"

    @property
    def stage(self) -> bool:
        """The run drives the stage through a pass (a stage program with a position logger)."""
        return self.request == "stage"


def _r(fault: str, phase: str, outcome: str, device: str = "", cause: str = "", **kw: Any) -> Row:
    return Row(fault, phase, outcome, device, cause, **kw)


S, M = "stage", "monitor"
ROWS: tuple[Row, ...] = (
    # DMD: module removed (ALP_DEVICE_REMOVED), a communication error (ALP_ERROR_COMM), memory full
    _r("dmd_unplug", "before", FAILED, "dmd", "removed"),
    _r("dmd_unplug", "upload", FAILED, "dmd", "removed"),
    _r("dmd_unplug", "armed", FAILED, "dmd", "removed", request=M),
    _r("dmd_unplug", "acquiring", FAILED, "dmd", "removed"),
    _r("dmd_unplug", "finishing", DEGRADED, "dmd", "removed"),
    _r("dmd_comm", "before", FAILED, "dmd", "ALP_ERROR_COMM"),
    _r("dmd_comm", "upload", FAILED, "dmd", "ALP_ERROR_COMM"),
    _r("dmd_comm", "armed", FAILED, "dmd", "ALP_ERROR_COMM", request=M),
    _r("dmd_comm", "finishing", DEGRADED, "dmd", "ALP_ERROR_COMM"),
    _r("dmd_memory_full", "before", FAILED, "dmd", "pictures free"),
    _r("dmd_flut_late", "acquiring", FAILED, "dmd", "fell behind", request="refill", small_only=True),
    # DAQ: overflow (and a host stall the buffer absorbs), sync edges missing, device removed
    _r("daq_overflow", "armed", FAILED, "daq", "overflow", request=M),
    _r("daq_overflow", "acquiring", FAILED, "daq", "overflow", request="long", full_only=True),
    _r("daq_stall", "armed", RECOVERED, request=M),
    _r("daq_stall", "acquiring", RECOVERED),
    _r("sync_missing", "before", FAILED, "daq", "sync"),
    _r("sync_missing", "upload", FAILED, "daq", "sync"),
    _r("sync_missing", "armed", FAILED, "daq", "timeout", request=M),
    _r("sync_missing", "acquiring", FAILED, "daq", "timeout"),
    _r("daq_removed", "before", FAILED, "daq", "lost"),
    _r("daq_removed", "upload", FAILED, "daq", "lost"),
    _r("daq_removed", "armed", FAILED, "daq", "lost", request=M),
    _r("daq_removed", "acquiring", FAILED, "daq", "lost"),
    _r("daq_removed", "finishing", DEGRADED, "daq", "lost"),
    # stage: silent, garbage bytes, stall fault (FS), limit hit (WL)
    _r("stage_silent", "before", FAILED, "stage", "timeout", request=S),
    _r("stage_silent", "upload", FAILED, "stage", "timeout", request=S),
    _r("stage_silent", "armed", FAILED, "stage", "timeout", request=M),
    _r("stage_silent", "acquiring", DEGRADED, "stage", "timeout", request=S),
    _r("stage_silent", "finishing", DEGRADED, "stage", "timeout", request=S),
    *(_r("stage_garbage", p, RECOVERED, request=M if p == "armed" else S)
      for p in ("before", "upload", "armed", "acquiring", "finishing")),
    *(_r(f, p, FAILED, "stage", flag, request=M if p == "armed" else S)
      for f, flag in (("stage_stall", "FS"), ("stage_limit", "WL")) for p in ("before", "armed")),
    *(_r(f, p, DEGRADED, "stage", flag, request=S)
      for f, flag in (("stage_stall", "FS"), ("stage_limit", "WL")) for p in ("acquiring", "finishing")),
)

#: where a recovered row's event is logged in the run's events
EVIDENCE = {"stage_garbage": "stage: garbage lines skipped"}


def rows(full: bool = False) -> list[Row]:
    return [r for r in ROWS if full or not r.full_only]


# ------------------------------------------------------------------ requests
def requests(bench_cfg: dict, M: int, frames: int = FRAMES) -> dict[str, dict]:
    """The run.start parameters of each kind of row.

    ``stage``: a 6 mm pass at 20 mm/s that outlasts the acquisition (so a stage fault
    can strike while finishing).  ``monitor``: the object carried in while armed.
    ``--full``'s overflow row needs a run longer than the DAQ's 2 s buffer: 8000 frames.
    ``refill``: 514 frames of 4 steps at 32 x 32 (5,140 shown, 2,054 unique), longer than the
    4,096 pictures the matrix's module has (``write_config``): the FLUT is refilled as it plays."""
    thr = 0.95 * abs(Bench.from_config(bench_cfg).full_entry_volts())
    none = {"kind": "none"}
    return {
        "track": {"mode": "track", "frames": frames, "steps": 4, "timeout_s": 120.0, "stage": none},
        "long": {"mode": "track", "frames": 8000, "steps": 4, "timeout_s": 120.0, "stage": none},
        "refill": {"mode": "track", "frames": 514 if M == 32 else 8194, "steps": 4 if M == 32 else 3,
                   "timeout_s": 120.0, "stage": none},
        "stage": {"mode": "track", "frames": frames, "steps": 4, "timeout_s": 120.0,
                  "stage": {"kind": "single_pass", "start_mm": 16.0, "end_mm": 22.0, "speed_mm_s": 20.0,
                            "log_hz": 200.0, "lead_s": 0.05}},
        # every field named: the shipped config's [run_defaults.monitor] is the demo's 128 x 128 recipe
        "monitor": {"mode": "monitor", "frames": frames, "steps": 3, "arm_timeout_s": 5.0, "timeout_s": 120.0,
                    "sampling": "sequential", "exit_below_threshold": False, "exit_frames": 20,
                    "threshold": {"value": thr, "unit": "V", "consecutive": 20},
                    "stage": {"kind": "single_pass", "start_mm": 0.0, "end_mm": 40.0 * M / 32,
                              "speed_mm_s": 40.0, "lead_s": 0.0}},
    }


# ------------------------------------------------------------------ the daemon
@dataclass
class Matrix:
    """One daemon on a config of its own, and what the rows need to run on it."""

    workdir: Path
    M: int
    cfg: Path
    daemon: Any
    store: RunStore
    requests: dict[str, dict]

    @classmethod
    def start(cls, workdir: Path, M: int = 32) -> Matrix:
        from harness import DaemonProcess
        from test_faults_process import write_config

        from fsitrack.config import load_config

        cfg = write_config(workdir, M)
        bench_cfg = load_config(cfg).to_bench_dict()
        d = DaemonProcess(cfg, wait=WAIT)
        return cls(workdir, M, cfg, d, RunStore(cfg.parent / "state"), requests(bench_cfg, M))

    def close(self) -> None:
        self.daemon.stop()


@dataclass
class Armed:
    """A row's fault in place for its run: ``undo()`` removes it once the run closed (the next run
    must be healthy); ``injected(run_id)`` says what was done to that run (empty: nothing, the row
    tested nothing)."""

    undo: Callable[[], None]
    injected: Callable[[str | None], list[str]]


def arm_device(m: Matrix, row: Row) -> Armed:
    """A device fault: armed over the socket for the next run (one-shot: nothing to undo)."""
    m.daemon.call("sim.fault", fault=row.fault, phase=row.phase)

    def injected(run_id: str | None) -> list[str]:
        last = m.daemon.call("sim.fault").get("last") or {}
        return list(last.get("injected", [])) if run_id and last.get("run_id") == run_id else []

    return Armed(lambda: None, injected)


#: row.kind -> arm(matrix, row) -> Armed; storage faults (disk full, state dir gone or
#: read-only) register theirs here and add their rows to ROWS
ARMERS: dict[str, Callable[[Matrix, Row], Armed]] = {"device": arm_device}


def one_run(m: Matrix, params: dict) -> dict:
    """``run.start`` over the socket, ``status`` polled until the run has closed, what it left."""
    from fsitrack.daemon.rpc import RpcError

    out: dict[str, Any] = {"polls": 0, "unanswered": 0, "run_id": None}
    try:
        with m.daemon.client(timeout=WAIT) as c:
            try:
                out["run_id"] = c.call("run.start", **params)["run_id"]
            except RpcError as e:  # refused before a run existed
                out["result"] = {"status": "failed", "reason": e.message, "refused": True}
                return out
            deadline = time.monotonic() + WAIT
            while time.monotonic() < deadline:
                s = c.call("status")
                out["polls"] += 1
                last = s.get("last_result") or {}
                if s["state"] == "idle" and last.get("run_id") == out["run_id"]:
                    out["result"] = last
                    break
                time.sleep(0.02)
            else:
                out["result"] = {"status": "timeout", "reason": f"not closed within {WAIT} s"}
            out["info"] = c.call("runs.get", run_id=out["run_id"])
    except (OSError, RpcError) as e:  # the daemon stopped answering
        out["unanswered"] += 1
        out.setdefault("result", {"status": "no answer", "reason": f"{type(e).__name__}: {e}"})
    return out


def reconstruct(m: Matrix, run_id: str) -> dict:
    """``fsitrack reconstruct RUN --json`` (the CLI's entry point, in-process) into a scratch dir."""
    from test_faults_process import reconstruct as cli_reconstruct

    rec = cli_reconstruct(m.cfg, run_id, m.workdir / "reconstructed" / run_id)
    text = rec.stdout.strip()
    doc = json.loads(text.splitlines()[-1]) if rec.returncode == 0 and text else {}
    return {"rc": rec.returncode, "doc": doc, "stderr": rec.stderr[-500:]}


def classify(result: dict) -> str:
    if result["status"] == "failed":
        return FAILED
    if result["status"] == "success" and result.get("degraded"):
        return DEGRADED
    if result["status"] == "success":
        return RECOVERED
    return result["status"]


def run_row(m: Matrix, row: Row) -> dict:
    """One row: the faulty run, then the same request healthy, both over the socket."""
    params = m.requests[row.request]
    armed = ARMERS[row.kind](m, row)
    try:
        first = one_run(m, params)
        injected = armed.injected(first["run_id"])
    finally:
        armed.undo()
    nxt = one_run(m, params)
    out = evaluate(m, row, first, nxt)
    out["injected"] = injected
    out["runs"] = sum(1 for r in (first, nxt) if r["run_id"])
    out["daemon_alive"] = (first["unanswered"] == 0 and nxt["unanswered"] == 0
                           and m.daemon.proc.poll() is None)
    out["held"] = _held(row, out)
    return out


def evaluate(m: Matrix, row: Row, first: dict, nxt: dict) -> dict:
    """What a row's two runs left: outcome, reason, samples against what was accepted, events."""
    result = first["result"]
    run_id = first["run_id"]
    out: dict[str, Any] = {"row": row, "result": result, "run_id": run_id, "outcome": classify(result),
                           "polls": first["polls"], "next": nxt["result"]}
    info = first.get("info") or {}
    stop = info.get("stop") or {}
    plan = (info.get("manifest") or {}).get("plan") or {}
    samples = m.store.read_samples(run_id) if run_id else np.empty(0)
    out["samples"] = int(samples.size)
    out["accepted"] = int(stop.get("samples_accepted", 0))
    out["written"] = int(stop.get("samples_written", -1))
    out["samples_lost"] = out["accepted"] - out["samples"]
    out["finite"] = bool(np.all(np.isfinite(samples)))
    out["events"] = m.store.read_events(run_id) if run_id else []
    ppf = int(plan.get("patterns_per_frame", 1))
    out["complete"] = out["samples"] == plan.get("length")  # every sample the plan displays
    if out["samples"] >= ppf:
        rec = reconstruct(m, run_id)
        out["reconstruct"] = rec
        out["reconstruct_ok"] = rec["rc"] == 0 and rec["doc"].get("samples") == out["samples"]
    else:  # not one frame: nothing to reconstruct
        out["reconstruct_ok"] = None
    out["next_ok"] = nxt["result"].get("status") == "success" and not nxt["result"].get("degraded")
    nxt_samples = m.store.read_samples(nxt["run_id"]) if nxt["run_id"] else np.empty(0)
    # the fast bench is deterministic: a run whose light the fault did not change (no stage
    # motion) stored exactly the start of what the healthy run of the same request stores
    out["prefix"] = samples.size <= nxt_samples.size and np.array_equal(samples, nxt_samples[: samples.size])
    messages = [e["message"] for e in out["events"]]
    out["logged"] = row.fault not in EVIDENCE or any(EVIDENCE[row.fault] in s for s in messages)
    return out


def _held(row: Row, out: dict) -> bool:
    result, reason = out["result"], out["result"].get("reason", "")
    ok = (out["outcome"] == row.outcome and out["samples_lost"] == 0 and out["written"] == out["samples"]
          and out["finite"] and out["reconstruct_ok"] is not False and out["daemon_alive"]
          and out["next_ok"] and bool(out["injected"]) and out["logged"])
    if row.request == "track":
        ok = ok and out["prefix"]
    if row.outcome == FAILED:
        ok = ok and reason.startswith(f"{row.device}:") and row.cause.lower() in reason.lower()
    else:
        ok = ok and (out["complete"] or row.request == "monitor")
    if row.outcome == DEGRADED:
        flag = result.get("degraded", "")
        ok = ok and flag.startswith(row.device) and row.cause.lower() in flag.lower()
        ok = ok and (("while finishing" in flag) == (row.phase == "finishing"))
    return bool(ok)


# ------------------------------------------------------------------ in-process (no daemon)
def run_row_inprocess(row: Row, workdir: Path, M: int = 32) -> dict:
    """The same row in this process: the daemon's ``Service`` (the same fault arming, rigs and run
    manager) without the socket.  Returns the faulty run's result, samples and events, and the
    next (healthy) run's result and samples."""
    from test_faults_process import write_config

    from fsitrack.config import load_config
    from fsitrack.daemon.service import Service

    cfg = load_config(write_config(workdir, M))
    svc = Service(cfg, cache_dir=workdir / "cache")
    params = requests(cfg.to_bench_dict(), M)[row.request]
    runs = []
    for fault in (True, False):
        if fault:
            svc.sim_fault(row.fault, row.phase)
        run_id = svc.run_start(params)["run_id"]
        runs.append((run_id, svc.manager.wait(WAIT)))
    (run_id, result), (next_id, nxt) = runs
    last = svc.faults.last or {}
    samples = svc.store.read_samples(run_id)
    return {"row": row, "run_id": run_id, "result": result, "outcome": classify(result), "next": nxt,
            "injected": last.get("injected", []) if last.get("run_id") == run_id else [],
            "samples": samples, "samples_lost": svc.store.get(run_id).stop["samples_accepted"] - samples.size,
            "events": svc.store.read_events(run_id), "next_samples": svc.store.read_samples(next_id)}


# ------------------------------------------------------------------ a RunManager of its own
def bench_config(M: int) -> dict:
    """A bench for in-process runs without a service config (gradient background, letter F)."""
    return {
        "clock": "fast",
        "optics": {"M": M, "N": M, "upsample": 2, "dmd_x0": 512 - M, "dmd_y0": 384 - M},
        "stage_mapping": {"direction": [1.0, 0.0], "mm_per_px": 0.435, "offset_px": [-30.0, M / 2 - 6]},
        "photodiode": {"alpha_v": 0.02, "dark_v": 0.02, "read_noise_v": 1e-3, "seed": 1},
        "wiring": {"sync_line": "/Dev1/PFI0"},
        "scene": {"object": "letter_f", "object_size_px": 10, "background": "gradient",
                  "background_level": 0.1},
    }


def manager(state: Path, M: int, on_bench: Callable[[Any], None] | None = None, **factory_kwargs: Any):
    """``(RunManager, RunStore)`` on :func:`bench_config` with a fast stage (tests of the run
    manager that need a bench hook, e.g. tests/reliability/test_soak_load.py)."""
    from fsitrack.acquire import rigs
    from fsitrack.acquire.manager import RunManager
    from fsitrack.sim.zaber_emulator import EmulatorSettings

    factory = rigs.sim_rig_factory(
        bench_config(M), stage_config={"max_speed_mm_s": 300.0, "max_accel_mm_s2": 5000.0, "timeout_s": 0.25},
        emulator_settings=EmulatorSettings(max_speed_limit_mm_s=300.0, accel_mm_s2=5000.0),
        on_bench=on_bench, **factory_kwargs)
    store = RunStore(state / "state")
    return RunManager(factory, store, (M, M, 2), cache_dir=state / "cache"), store


def request(row: Row, bench_cfg: dict, frames: int = FRAMES):
    """The ``RunRequest`` of a row's kind of run on ``bench_cfg`` (see :func:`requests`)."""
    from fsitrack.config.request import RunRequest

    M = bench_cfg["optics"]["M"]
    return RunRequest(**{**requests(bench_cfg, M, frames)[row.request], "frames": frames})


# ------------------------------------------------------------------ the table
def table(results: list[dict]) -> str:
    head = (f"{'fault':<14} {'phase':<10} {'runs':>4}  {'expected':<9} {'got':<9} {'as expected':<11} "
            f"{'lost':>4}  {'daemon alive':<12} {'next ok':<7}")
    lines = [head, "-" * len(head)]
    for r in results:
        row = r["row"]
        lines.append(f"{row.fault:<14} {row.phase:<10} {r['runs']:>4}  {row.outcome:<9} {r['outcome']:<9} "
                     f"{'yes' if r['held'] else 'NO':<11} {r['samples_lost']:>4}  "
                     f"{'yes' if r['daemon_alive'] else 'NO':<12} {'yes' if r['next_ok'] else 'NO':<7}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="128 x 128 FOV (default 32 x 32)")
    ap.add_argument("--kills", type=int, default=0, help="also N SIGKILLs through the daemon")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", default=None, help="run the rows whose id (fault@phase) contains this")
    ap.add_argument("--no-storage", action="store_true",
                    help="skip the storage rows (bench/storage_faults.py: disk full, state dir deleted or "
                         "read-only; about 8 min, partly on the realtime clock)")
    a = ap.parse_args(argv)
    logging.getLogger().setLevel(logging.ERROR)
    M = 128 if a.full else 32
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        m = Matrix.start(Path(tmp), M)
        try:
            for row in (r for r in rows(a.full) if not (a.full and r.small_only)):
                if a.only is None or a.only in row.id:
                    results.append(run_row(m, row))
        finally:
            m.close()
    print(table(results))
    summary = {"rows": len(results), "held": sum(r["held"] for r in results),
               "samples_lost": sum(r["samples_lost"] for r in results)}
    if not a.no_storage:  # the storage rows: their own runner and table, the same totals
        import storage_faults as sf

        stored = [sf.run_row(row) for row in sf.ROWS if a.only is None or a.only in row.id]
        ran = [r for r in stored if not r.get("skipped")]
        print()
        print(sf.table(stored))
        summary.update(rows=summary["rows"] + len(ran),
                       held=summary["held"] + sum(bool(r["held"]) for r in ran),
                       samples_lost=summary["samples_lost"] + sum(r["lost"] for r in ran),
                       storage_skipped=len(stored) - len(ran))
    if a.kills:
        import test_faults_process as proc

        with tempfile.TemporaryDirectory() as tmp:
            kills = proc.kill_series(Path(tmp), a.kills, seed=a.seed)
        ok = sum(k["ok"] for k in kills)
        print(f"SIGKILL series: {ok}/{len(kills)} interrupted, prefix identical, reconstruct ok")
        summary.update(kills=len(kills), kills_held=ok)
    print(json.dumps(summary))
    return 0 if summary["held"] == summary["rows"] else 1


if __name__ == "__main__":
    sys.exit(main())
