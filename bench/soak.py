"""Soak: back-to-back monitor runs through a daemon child process, an hour of bench time.

``fsitrack daemon`` runs as a child process (``tests/harness.py``'s ``DaemonProcess``) on the
shipped sim config (fast bench clock, 20 kHz pattern rate), shrunk to 32 x 32 like the
SIGKILL series (``tests/reliability/test_faults_process.py``'s ``write_config``), or at its
full 128 x 128 with ``--full``.  Monitor runs follow each other until their bench time adds up
to ``--bench-seconds`` (3600): each run homes the stage on its fresh bench, records the
background, arms, and the stage carries the object across the FOV (left to right on even runs,
right to left on odd ones) at 100 mm/s; the entry threshold is 95 % of the full-entry signal
(the object wholly in view), and the run exits once the tracked object has left the FOV.

Between runs (idle) the daemon's RSS, open file descriptors and threads are read from
``/proc/PID``.  After ``--warmup`` runs (plan cache, lazy imports and JIT, the allocator's
arenas filling: RSS climbs for the first ~10 runs, then holds) they must not grow: fds and
threads not at all (every run opens and closes its own devices, files and threads), RSS by at
most ``RSS_BOUND_MB`` (median of the last quarter of the samples after the warm-up minus the
median of the first quarter: RSS steps between a few levels as big arrays come and go, so
two single samples would measure the step, not a trend) and ``RSS_SLOPE_BOUND_MB_PER_H``
fitted per bench hour (see ``bounds()`` for why those numbers).

No sample lost: the DAQ fake's delivery tap (``FSITRACK_SIM_DAQ_TAP``, see
``fsitrack.sim.daq_interpreter``) records, per DAQ task of the daemon, how many values it
handed to the driver and their sha256.  Every run's stored samples (``RunStore.read_samples``)
must equal its acquisition task's record, and its stored background the background task's, in
count and digest.  (A reference run cannot stand in for what was emitted: on the fast bench the
samples past a monitor exit depend on thread timing, so two runs of one request differ.)

Progress goes to stderr; the table and figures to stdout, the JSON last:
``{"rss_growth_mb", "fd_growth", "thread_growth", "samples_lost", ...}``.

    python bench/soak.py                      # one hour of bench time, 32 x 32
    python bench/soak.py --bench-seconds 120  # shorter
    python bench/soak.py --full               # the shipped 128 x 128
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT / "tests"))
from _common import emit  # noqa: E402
from harness import DaemonProcess  # noqa: E402

from fsitrack.config import default_config_path, load_config  # noqa: E402
from fsitrack.sim.bench import Bench  # noqa: E402
from fsitrack.sim.daq_interpreter import TAP_ENV, samples_digest  # noqa: E402
from fsitrack.store.store import RunStore  # noqa: E402


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = sys.modules.setdefault(name, importlib.util.module_from_spec(spec))
    spec.loader.exec_module(mod)
    return mod


#: ``write_config`` (the shipped sim config at 32 x 32) of the SIGKILL series
write_config = _load(ROOT / "tests" / "reliability" / "test_faults_process.py",
                     "_fsitrack_faults_process").write_config

SPEED_MM_S = 100.0
#: after the warm-up, RSS may grow by this much in all, and by this much per bench hour (fit)
RSS_BOUND_MB = 16.0
RSS_SLOPE_BOUND_MB_PER_H = 16.0


def bounds() -> dict:
    """The bounds the soak holds the daemon to, and why.

    * fds, threads: 0.  A run opens its rig, files and threads and closes them all; between
      runs the daemon holds the same set (socket, log, the two soak clients, the handler pool).
      One leaked descriptor or thread per run would be hundreds after an hour.
    * RSS: 16 MB after the warm-up, and a fitted slope under 16 MB per bench hour.  The
      smallest thing a run could leak that matters is a run's pipeline or bench: at 32 x 32 a
      bench's count cache alone is 5,141 slots x 1,024 px = 5 MB, so one leaked per run is
      ~1.3 GB an hour (255 runs); a leaked event list or snapshot per run (~100 kB) is ~25 MB an
      hour, over both bounds.  Allocator noise (arenas, numpy temporaries) stays within a few MB.
    """
    return {"fd_growth": 0, "thread_growth": 0, "rss_growth_mb": RSS_BOUND_MB,
            "rss_slope_mb_per_h": RSS_SLOPE_BOUND_MB_PER_H}


def soak_config(tmp: Path, full: bool = False) -> Path:
    """The shipped sim config with its state under ``tmp``: 32 x 32 (``write_config``) or as shipped."""
    if not full:
        return write_config(tmp)
    text = default_config_path().read_text()
    old = 'state_dir = "~/.local/state/fsitrack"'
    assert old in text, old
    cfg = tmp / "sim.toml"
    cfg.write_text(text.replace(old, f'state_dir = "{tmp / "state"}"', 1))
    return cfg


def monitor_request(conf, index: int) -> dict:
    """Run ``index``'s request: the object carried across the FOV and out, left to right on even
    runs, right to left on odd runs."""
    b = conf.to_bench_dict()
    M = conf.optics.M
    sm = b["stage_mapping"]
    (dx, _dy), (off_x, _), mpp = sm["direction"], sm["offset_px"], sm["mm_per_px"]
    assert dx > 0, "the soak's passes assume the stage moves the object along +x"
    out_mm = (M - off_x) * mpp / dx + 5.0  # top-left past the right edge, and a margin
    frames = 514 if M <= 32 else 2000
    crossing_s = M * mpp / SPEED_MM_S  # wholly in view (top-left 0) to gone (top-left M)
    plan_s = frames * (4 + 6) / conf.optics.pattern_rate_hz
    assert crossing_s < 0.8 * plan_s, (crossing_s, plan_s)
    start, end = (0.0, out_mm) if index % 2 == 0 else (out_mm, 0.0)
    thr = 0.95 * abs(Bench.from_config(b).full_entry_volts())
    # every field the soak relies on is named: the shipped config's [run_defaults.monitor] (the
    # demo's recipe: interval sampling, 1,200 frames, a signal exit at 95 %) is not for 32 x 32
    return {"mode": "monitor", "frames": frames, "steps": 4, "sampling": "sequential",
            "exit_below_threshold": False, "exit_frames": 20,
            "threshold": {"value": thr, "unit": "V", "consecutive": 20},
            "stage": {"kind": "single_pass", "start_mm": start, "end_mm": end, "speed_mm_s": SPEED_MM_S},
            "metadata": {"soak_run": str(index)}}


def proc_sample(pid: int, reads: int = 3) -> dict:
    """RSS (MB), open fds and threads of ``pid``; fds and threads the least of ``reads`` reads
    20 ms apart (a run thread in the middle of exiting is not a leak)."""
    fds, threads, rss = [], [], 0.0
    for k in range(reads):
        status = Path(f"/proc/{pid}/status").read_text()
        rss = int(re.search(r"VmRSS:\s+(\d+)", status).group(1)) / 1024
        threads.append(int(re.search(r"Threads:\s+(\d+)", status).group(1)))
        fds.append(len(os.listdir(f"/proc/{pid}/fd")))
        if k + 1 < reads:
            time.sleep(0.02)
    return {"rss_mb": rss, "fds": min(fds), "threads": min(threads)}


class Tap:
    """The new records of a delivery tap file, as they come."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0

    def new(self) -> list[dict]:
        if not self.path.exists():
            return []
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        self.offset += end
        return [json.loads(line) for line in data[:end].splitlines() if line.strip()]


def tapped_daemon(cfg: Path, tap: Tap) -> DaemonProcess:
    """A daemon child process on ``cfg`` whose DAQ fake writes its delivery tap to ``tap.path``
    (the child inherits ``FSITRACK_SIM_DAQ_TAP``; this process's environment is left as it was)."""
    old = os.environ.get(TAP_ENV)
    os.environ[TAP_ENV] = str(tap.path)
    try:
        return DaemonProcess(cfg)
    finally:
        if old is None:
            os.environ.pop(TAP_ENV, None)
        else:
            os.environ[TAP_ENV] = old


def check_run(store: RunStore, run_id: str, records: list[dict]) -> dict:
    """Compare a closed monitor run's stored samples and background with what its DAQ tasks
    delivered.  A monitor run's tasks: pre-flight, background (per pattern), armed (internal
    clock), acquisition (per pattern)."""
    kinds = [r["clock"] for r in records]
    shaped = len(records) >= 3 and kinds[-3:] == ["external", "internal", "external"]
    samples = store.read_samples(run_id)
    background = store.read_background(run_id)
    if background is None:
        background = np.empty(0)
    acq = records[-1] if shaped else {"samples": 0, "sha256": ""}
    bg = records[-3] if shaped else {"samples": 0, "sha256": ""}
    match = samples.size == acq["samples"] and samples_digest(samples) == acq["sha256"]
    bg_match = background.size == bg["samples"] and samples_digest(background) == bg["sha256"]
    stage = store.read_stage_log(run_id)
    ends = [r["end_time"] for r in records] + ([float(stage.t_s[-1])] if len(stage.t_s) else [])
    return {"shaped": shaped, "delivered": int(acq["samples"]), "stored": int(samples.size),
            "match": match, "bg_delivered": int(bg["samples"]), "bg_stored": int(background.size),
            "bg_match": bg_match,
            "lost": max(0, int(acq["samples"]) - samples.size) + max(0, int(bg["samples"]) - background.size),
            "bench_s": max(ends) if ends else 0.0,
            "armed_s": (records[-2]["end_time"] - records[-2]["start_time"]) if shaped else 0.0}


def _held(row: dict) -> bool:
    """The run is what it should be: a success whose stored data is what the DAQ delivered."""
    return row["status"] == "success" and row["shaped"] and row["match"] and row["bg_match"]


def slope_per_hour(hours: list[float], values: list[float]) -> float:
    if len(hours) < 3 or hours[-1] - hours[0] <= 0:
        return 0.0
    return float(np.polyfit(np.asarray(hours), np.asarray(values, dtype=float), 1)[0])


def soak(tmp: Path, bench_seconds: float = 3600.0, *, full: bool = False, warmup: int = 10,
         max_runs: int | None = None, keep_runs: bool = False, progress=None) -> dict:
    """Run the soak in ``tmp``; returns ``{"rows": [...], "figures": {...}}``."""
    cfg = soak_config(tmp, full)
    conf = load_config(cfg)
    rate = conf.optics.pattern_rate_hz
    tap = Tap(tmp / "daq-tap.jsonl")
    d = tapped_daemon(cfg, tap)
    pid = d.proc.pid
    store = RunStore(tmp / "state")
    rows: list[dict] = []
    events = 0
    t0 = time.monotonic()
    last_print = 0.0
    bench_total = 0.0
    rc = None
    try:
        with d.client(timeout=120) as calls, d.client(timeout=120) as sub:
            stream = sub.subscribe(timeout=120)  # TimeoutError: a guard, a run never takes that long
            tap.new()  # the probe at start-up opened no DAQ task; nothing should be there
            i = 0
            while bench_total < bench_seconds and (max_runs is None or i < max_runs):
                run_id = calls.call("run.start", **monitor_request(conf, i))["run_id"]
                for e in stream:
                    events += 1
                    if e.get("kind") == "run_closed" and e.get("run_id") == run_id:
                        closed = e
                        break
                else:
                    raise RuntimeError(f"the daemon closed the event stream during {run_id}")
                chk = check_run(store, run_id, tap.new())
                p = proc_sample(pid)
                bench_total += chk["bench_s"]
                row = {"run": i + 1, "run_id": run_id, "status": closed["status"], "reason": closed["reason"],
                       "wall_s": time.monotonic() - t0, "bench_total_s": bench_total, **chk, **p}
                rows.append(row)
                prev = rows[-2] if len(rows) >= 2 else None  # the newest stays: run ids count up from it
                if not keep_runs and prev is not None and _held(prev):
                    shutil.rmtree(store.run_dir(prev["run_id"]), ignore_errors=True)
                now = time.monotonic()
                if progress is not None and (now - last_print >= 5.0 or i == 0):
                    last_print = now
                    progress(f"[{min(100.0, 100 * bench_total / bench_seconds):5.1f} %] run {i + 1:4d}  "
                             f"bench {bench_total:7.1f} s  wall {now - t0:6.1f} s  "
                             f"rss {p['rss_mb']:6.1f} MB  fds {p['fds']}  threads {p['threads']}  "
                             f"lost {sum(r['lost'] for r in rows)}  mismatched "
                             f"{sum(not (r['match'] and r['bg_match']) for r in rows)}")
                i += 1
    finally:
        rc = d.stop()
    return {"rows": rows, "figures": figures(rows, warmup, rate, time.monotonic() - t0, events, rc)}


def figures(rows: list[dict], warmup: int, rate: float, wall_s: float, events: int, rc: int | None) -> dict:
    if not rows:
        raise RuntimeError("no run completed")
    w = min(max(warmup, 1), len(rows)) - 1  # the baseline: the state after the warm-up runs
    base, last = rows[w], rows[-1]
    after = rows[w:]
    hours = [r["bench_total_s"] / 3600 for r in after]
    bench_total = last["bench_total_s"]
    q = max(1, len(after) // 4)
    rss_early = float(np.median([r["rss_mb"] for r in after[:q]]))
    rss_late = float(np.median([r["rss_mb"] for r in after[-q:]]))
    f = {
        "runs": len(rows), "warmup_runs": w + 1, "bench_s": bench_total, "wall_s": wall_s,
        "bench_per_wall": bench_total / wall_s if wall_s > 0 else 0.0,
        "wall_s_per_bench_hour": wall_s * 3600 / bench_total if bench_total > 0 else 0.0,
        "rss_start_mb": rows[0]["rss_mb"], "rss_base_mb": base["rss_mb"], "rss_end_mb": last["rss_mb"],
        "rss_max_mb": max(r["rss_mb"] for r in after),
        "rss_early_mb": rss_early, "rss_late_mb": rss_late, "rss_growth_mb": rss_late - rss_early,
        "rss_slope_mb_per_h": slope_per_hour(hours, [r["rss_mb"] for r in after]),
        "fd_base": base["fds"], "fd_growth": max(r["fds"] for r in after) - base["fds"],
        "thread_base": base["threads"], "thread_growth": max(r["threads"] for r in after) - base["threads"],
        "samples_stored": sum(r["stored"] for r in rows),
        "samples_delivered": sum(r["delivered"] for r in rows),
        "samples_lost": sum(r["lost"] for r in rows),
        "runs_mismatched": sum(not (r["match"] and r["bg_match"] and r["shaped"]) for r in rows),
        "runs_not_success": sum(r["status"] != "success" for r in rows),
        "runs_left_fov": sum("left the FOV" in r["reason"] for r in rows),
        "acquired_bench_s": sum(r["stored"] for r in rows) / rate,
        "armed_bench_s": sum(r["armed_s"] for r in rows),
        "events_received": events, "daemon_exit_code": rc,
    }
    b = bounds()
    f["held"] = bool(f["fd_growth"] <= b["fd_growth"] and f["thread_growth"] <= b["thread_growth"]
                     and f["rss_growth_mb"] <= b["rss_growth_mb"]
                     and f["rss_slope_mb_per_h"] <= b["rss_slope_mb_per_h"]
                     and f["samples_lost"] == 0 and f["runs_mismatched"] == 0)
    return f


def table(rows: list[dict], n: int = 12) -> list[str]:
    pick = sorted({round(k * (len(rows) - 1) / max(n - 1, 1)) for k in range(n)})
    out = [f"{'run':>5} {'bench s':>8} {'wall s':>7} {'rss MB':>7} {'fds':>4} {'thr':>4} "
           f"{'stored':>7} {'deliv.':>7} {'lost':>5} {'match':>5}  exit"]
    for k in pick:
        r = rows[k]
        out.append(f"{r['run']:5d} {r['bench_total_s']:8.1f} {r['wall_s']:7.1f} {r['rss_mb']:7.1f} "
                   f"{r['fds']:4d} {r['threads']:4d} {r['stored']:7d} {r['delivered']:7d} {r['lost']:5d} "
                   f"{'yes' if r['match'] and r['bg_match'] else 'NO':>5}  {r['reason'][:40]}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench-seconds", type=float, default=3600.0, help="total bench time of the runs")
    ap.add_argument("--full", action="store_true", help="the shipped 128 x 128 config (default 32 x 32)")
    ap.add_argument("--warmup", type=int, default=10, help="runs before the baseline is taken")
    ap.add_argument("--max-runs", type=int, default=None)
    ap.add_argument("--keep-runs", action="store_true", help="keep every run directory (default: the last)")
    ap.add_argument("--dir", type=Path, default=None, help="work directory (default: a temporary one)")
    ap.add_argument("--rows", type=Path, default=None, help="write every run's row to this JSON file")
    a = ap.parse_args(argv)
    tmp = Path(a.dir) if a.dir else Path(tempfile.mkdtemp(prefix="fsitrack-soak-"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        out = soak(tmp, a.bench_seconds, full=a.full, warmup=a.warmup, max_runs=a.max_runs,
                   keep_runs=a.keep_runs, progress=lambda s: print(s, file=sys.stderr, flush=True))
    finally:
        if a.dir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    rows, f = out["rows"], out["figures"]
    if a.rows is not None:
        a.rows.write_text(json.dumps({"rows": rows, "figures": f, "bounds": bounds()}, indent=1))
    print("\n".join(table(rows)))
    print()
    print(f"runs {f['runs']} ({f['runs_left_fov']} left the FOV, {f['runs_not_success']} not success), "
          f"bench time {f['bench_s']:.1f} s in {f['wall_s']:.1f} s wall "
          f"({f['bench_per_wall']:.2f}x real time; "
          f"one bench hour = {f['wall_s_per_bench_hour'] / 60:.1f} min wall here)")
    print(f"  of the bench time: acquiring {f['acquired_bench_s']:.1f} s, armed {f['armed_bench_s']:.1f} s, "
          f"the rest homing the fresh stage, background, pre-flight and the stage program's tail")
    print(f"RSS {f['rss_start_mb']:.1f} MB at run 1, {f['rss_base_mb']:.1f} MB after "
          f"{f['warmup_runs']} warm-up runs, {f['rss_end_mb']:.1f} MB at the end "
          f"(max {f['rss_max_mb']:.1f}); "
          f"median first/last quarter after the warm-up {f['rss_early_mb']:.1f} / {f['rss_late_mb']:.1f} MB: "
          f"growth {f['rss_growth_mb']:+.1f} MB, "
          f"slope {f['rss_slope_mb_per_h']:+.2f} MB per bench hour "
          f"(bound {RSS_BOUND_MB:g} MB, {RSS_SLOPE_BOUND_MB_PER_H:g} MB/h)")
    print(f"fds {f['fd_base']} -> growth {f['fd_growth']} (bound 0); threads {f['thread_base']} -> growth "
          f"{f['thread_growth']} (bound 0)")
    print(f"samples: {f['samples_stored']} stored, {f['samples_delivered']} delivered by the DAQ, "
          f"{f['samples_lost']} lost, {f['runs_mismatched']} runs not identical to what was delivered")
    print(f"events received by the subscribed client: {f['events_received']}; daemon exit code "
          f"{f['daemon_exit_code']}; held: {f['held']}")
    emit({"rss_growth_mb": f["rss_growth_mb"], "fd_growth": f["fd_growth"],
          "thread_growth": f["thread_growth"],
          "samples_lost": f["samples_lost"], "rss_slope_mb_per_h": f["rss_slope_mb_per_h"],
          "runs": f["runs"], "runs_mismatched": f["runs_mismatched"], "bench_s": f["bench_s"],
          "wall_s": f["wall_s"], "held": f["held"]})
    return 0 if f["held"] else 1


if __name__ == "__main__":
    sys.exit(main())
