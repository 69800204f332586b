"""The live view with N real browser windows open: samples lost, the acquisition loop's longest
stall against a baseline without the view, and what each page drew.

A sim daemon child on the realtime clock (128 x 128, 20 kHz, the DAQ fake's delivery tapped, as
``bench/load.py``) first runs ``--runs`` track runs with no view and no client (the baseline),
then a view server (a thread of this process) gets ``--windows`` windows of one headless
Chromium (Debian's, through chromium-driver; each window its own renderer process), all on
the page, and the same runs acquire again.  Per window: the live image updates it drew, its
update rate, its snapshot-to-pixel latency (timed in the page, as ``bench/view_page.py``).
From the runs' stop records: the acquisition loop's longest block and longest wait for the
pipeline's lock; from the tap: samples stored against those delivered.

    python bench/view_browsers.py [--windows 20] [--runs 3] [--small]

Last line JSON: ``{"windows", "samples_lost", "loop_max_ms", "baseline_loop_max_ms", ...}``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _common import emit  # noqa: E402
from load import _max, cpu_seconds, load_config, run_and_check, track_request  # noqa: E402
from soak import Tap, tapped_daemon  # noqa: E402
from view_harness import CHROME_FLAGS, CHROMEDRIVER, CHROMIUM, ViewThread  # noqa: E402

from fsitrack.store.store import RunStore  # noqa: E402

WAIT = 180.0  # failure guard for every wait, not a threshold
#: a window that is not in front must not be throttled (headless windows all draw)
NO_THROTTLE = ("--disable-renderer-backgrounding", "--disable-background-timer-throttling",
               "--disable-backgrounding-occluded-windows")


def page_figures(drv) -> dict:
    return drv.execute_script(
        "const v = window.fsiview; return {connected: v.connected, updates: v.updates, "
        "lat: v.latencies, times: v.frameTimes, drawn: v.drawn.map(d => d.final), errors: v.errors, "
        "drawMs: v.drawMs, skipped: v.skipped}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--small", action="store_true", help="the 32 x 32 config (default 128 x 128)")
    a = ap.parse_args(argv)
    if CHROMIUM is None or CHROMEDRIVER is None:
        print("needs chromium and chromium-driver (apt-get install -y chromium chromium-driver)",
              file=sys.stderr)
        return 2
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from fsitrack.config import load_config as read_config

    def say(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="fsitrack-view-browsers-"))
    cfg = load_config(tmp, small=a.small)
    req = track_request(read_config(cfg))
    tap = Tap(tmp / "daq-tap.jsonl")
    d = tapped_daemon(cfg, tap)
    store = RunStore(tmp / "state")
    drv = None
    view = ViewThread(str(d.socket))
    try:
        with d.client(timeout=WAIT) as c:
            base = run_and_check(c, req, tap, store, a.runs, lambda s: say("baseline, no view: " + s))
        url = view.start()
        opts = webdriver.ChromeOptions()
        opts.binary_location = CHROMIUM
        for f in (*CHROME_FLAGS, *NO_THROTTLE):
            opts.add_argument(f)
        opts.add_argument(f"--user-data-dir={tmp / 'profile'}")
        drv = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
        drv.set_script_timeout(60)
        handles = []
        for k in range(a.windows):
            if k:
                drv.switch_to.new_window("window")
            drv.get(url)
            handles.append(drv.current_window_handle)
        deadline = time.monotonic() + WAIT
        for h in handles:
            drv.switch_to.window(h)
            while not drv.execute_script("return !!(window.fsiview && window.fsiview.connected "
                                         "&& window.fsiview.daemonUp)"):
                if time.monotonic() > deadline:
                    raise RuntimeError("a window did not connect")
                time.sleep(0.1)
        say(f"{a.windows} Chromium windows on the page, each connected")
        before = []
        for h in handles:
            drv.switch_to.window(h)
            before.append(page_figures(drv)["updates"])
        with d.client(timeout=WAIT) as c:
            t0, cpu0 = time.monotonic(), cpu_seconds(d.proc.pid)
            rows = run_and_check(c, req, tap, store, a.runs, lambda s: say(f"{a.windows} windows: " + s))
            time.sleep(2.0)  # the last result reaches every window
            wall, cpu = time.monotonic() - t0, cpu_seconds(d.proc.pid) - cpu0
        pages = []
        for h in handles:
            drv.switch_to.window(h)
            pages.append(page_figures(drv))
        hub = view.server.hub.stats()
        feed = dict(view.server.feed.stats)
    finally:
        if drv is not None:
            drv.quit()
        view.stop()
        rc = d.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    live_updates, rates, lat = [], [], []
    draw_ms = [x for p in pages for x in p["drawMs"]]
    skipped = [p["skipped"] for p in pages]
    for p, n0 in zip(pages, before, strict=True):
        t = [x for x, final in zip(p["times"], p["drawn"], strict=True) if not final]
        live_updates.append(p["updates"] - n0)
        lat.extend(p["lat"])
        # the page's update rate while a run acquires: per run, updates over their time span
        gaps = np.diff(t) if len(t) > 1 else np.array([])
        in_run = gaps[gaps < 1000.0]  # the gaps between runs are not the page's rate
        if in_run.size:
            rates.append(1e3 / float(np.median(in_run)))
    lat_a = np.asarray(lat) if lat else np.array([np.nan])
    f = {"windows": a.windows, "runs": len(rows), "runs_success": sum(r["status"] == "success" for r in rows),
         "wall_s": wall, "daemon_cpu_s": cpu,
         "samples_expected": sum(r["expected"] for r in rows),
         "samples_stored": sum(r["stored"] for r in rows),
         "samples_delivered": sum(r["delivered"] for r in rows), "samples_lost": sum(r["lost"] for r in rows),
         "runs_mismatched": sum(not r["match"] for r in rows),
         "loop_max_ms": _max(rows, "loop_max_ms"), "lock_wait_max_ms": _max(rows, "lock_wait_max_ms"),
         "baseline_loop_max_ms": _max(base, "loop_max_ms"),
         "baseline_lock_wait_max_ms": _max(base, "lock_wait_max_ms"),
         "baseline_samples_lost": sum(r["lost"] for r in base),
         "feed_snapshots": feed["snapshots"], "view_dropped": hub["dropped"],
         "updates_per_window_min": min(live_updates), "updates_per_window_max": max(live_updates),
         "update_rate_hz_median": float(np.median(rates)) if rates else None,
         "update_rate_hz_min": float(min(rates)) if rates else None,
         "latency_p50_ms": float(np.percentile(lat_a, 50)), "latency_p99_ms": float(np.percentile(lat_a, 99)),
         "latency_max_ms": float(np.max(lat_a)), "page_errors": sum(len(p["errors"]) for p in pages),
         "draw_ms_p50": float(np.median(draw_ms)) if draw_ms else None,
         "frames_skipped_per_window_max": max(skipped), "frames_skipped_total": sum(skipped),
         "daemon_exit_code": rc}
    print(f"{f['windows']} Chromium windows; {f['runs']} runs ({f['runs_success']} success) in {wall:.1f} s; "
          f"daemon CPU {cpu:.1f} s")
    print(f"samples: {f['samples_expected']} expected, {f['samples_stored']} stored, "
          f"{f['samples_delivered']} delivered by the DAQ, {f['samples_lost']} lost, "
          f"{f['runs_mismatched']} runs not identical "
          f"(baseline: {f['baseline_samples_lost']} lost)")
    print(f"acquisition loop, longest block: {f['loop_max_ms']} ms with the windows, "
          f"{f['baseline_loop_max_ms']} ms without (longest pipeline lock wait {f['lock_wait_max_ms']} ms, "
          f"baseline {f['baseline_lock_wait_max_ms']} ms)")
    print(f"per window: {f['updates_per_window_min']}..{f['updates_per_window_max']} live updates drawn "
          f"({f['feed_snapshots']} snapshots fetched by the view), update rate median "
          f"{f['update_rate_hz_median']} /s (slowest window {f['update_rate_hz_min']}); snapshot-to-pixel "
          f"p50 {f['latency_p50_ms']:.1f} ms, p99 {f['latency_p99_ms']:.1f} ms; view queues dropped "
          f"{f['view_dropped']}; page errors {f['page_errors']}; "
          f"drawing one frame p50 {f['draw_ms_p50']} ms; "
          f"frames skipped for a newer one (the page behind): {f['frames_skipped_total']} in all, at most "
          f"{f['frames_skipped_per_window_max']} in a window")
    emit(f)
    ok = f["samples_lost"] == 0 and f["runs_mismatched"] == 0 and f["baseline_samples_lost"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
