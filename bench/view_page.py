"""The live view in headless Chromium: the page's update rate and its snapshot-to-pixel latency,
measured in the page (performance.timeOrigin + performance.now() when the frame is painted,
minus the snapshot's publication time), and a screenshot of the page mid-run.

A sim daemon child on the realtime clock (128 x 128, 20 kHz) runs ``--runs`` monitor runs of
the demo (the object carried through the FOV, the trigger, the exit rule), the stage at a third of the
demo's speed, then a track run; the screenshot is taken in the last monitor run, 30 % in.

    python bench/view_page.py [--runs 2] [--screenshot docs/view-live.png] [--armed-screenshot PNG]
                              [--final-screenshot PNG]

Last line JSON: ``{"updates", "update_rate_hz", "latency_p50_ms", "latency_p99_ms", ...}``, with
``draw_ms_p50`` (the page's time to draw one image or edges frame: colour map, colourbar, scale
bar) and ``frames_skipped`` (frames a newer one replaced before it was drawn).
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
from harness import DaemonProcess  # noqa: E402
from view_harness import CHROME_FLAGS, CHROMEDRIVER, CHROMIUM, ViewThread, sim_config  # noqa: E402

WAIT = 120.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--screenshot", type=Path, default=None)
    ap.add_argument("--armed-screenshot", type=Path, default=None,
                    help="the page while the first monitor run is armed (its photodiode stream live)")
    ap.add_argument("--final-screenshot", type=Path, default=None,
                    help="the whole page once the last run's results are on screen, a past run's panel open")
    a = ap.parse_args(argv)
    if CHROMIUM is None or CHROMEDRIVER is None:
        print("needs chromium and chromium-driver (apt-get install -y chromium chromium-driver)",
              file=sys.stderr)
        return 2
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from fsitrack.cli.demo import DEMO_RUN
    from fsitrack.config import load_config

    tmp = Path(tempfile.mkdtemp(prefix="fsitrack-view-page-"))
    cfg = sim_config(tmp)
    conf = load_config(cfg)
    # the demo's monitor run ([run_defaults.monitor]) with the stage at a third of its speed:
    # about 1 s in view at 20 kHz
    stage = conf.run_defaults.request_base("monitor")["stage"]
    monitor = dict(DEMO_RUN, frames=2000, threshold={"value": 0.98, "unit": "full", "consecutive": 20},
                   stage=dict(stage, speed_mm_s=60.0))
    track = {"mode": "track", "frames": 2000,
             "stage": {"kind": "single_pass", "start_mm": 0.0, "end_mm": 30.0, "speed_mm_s": 30.0}}
    d = DaemonProcess(cfg)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in CHROME_FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={tmp / 'profile'}")
    drv = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    try:
        with ViewThread(d.socket) as v:
            drv.get(v.url)
            rows = []
            armed_shot = False
            for i in range(a.runs + 1):
                req = monitor if i < a.runs else track
                n0 = drv.execute_script("return window.fsiview.latencies.length")
                run_id = d.call("run.start", **req)["run_id"]
                shot = False
                deadline = time.monotonic() + WAIT
                while time.monotonic() < deadline:
                    st = drv.execute_script("const v = window.fsiview; return [v.snapshot, v.result && "
                                            "v.result.run_id]")
                    snap, done = st
                    mid = (snap and snap.get("run_id") == run_id and snap["state"] == "acquiring"
                           and snap["frames_done"] > 0.3 * snap["frames_total"])
                    armed = (snap and snap.get("run_id") == run_id and snap["state"] == "armed"
                             and (snap.get("monitor") or {}).get("level_v") is not None)
                    if a.armed_screenshot and not armed_shot and armed:
                        time.sleep(0.15)  # a snapshot or two later: the page has drawn it
                        drv.save_screenshot(str(a.armed_screenshot))
                        armed_shot = True
                    if a.screenshot and not shot and i == a.runs - 1 and mid:
                        drv.save_screenshot(str(a.screenshot))
                        shot = True
                    if done == run_id:
                        break
                    time.sleep(0.02)
                got = drv.execute_script("const v = window.fsiview; return [v.latencies.slice(arguments[0]), "
                                         "v.frameTimes, v.drawn]", n0)
                lat = got[0]
                live_t = [t for t, dr in zip(got[1], got[2], strict=True) if not dr["final"]][-len(lat):]
                rate = (len(live_t) - 1) / ((live_t[-1] - live_t[0]) / 1e3) if len(live_t) > 1 else 0.0
                rows.append({"run_id": run_id, "mode": req["mode"], "updates": len(lat), "rate_hz": rate,
                             "latency_ms": lat})
                print(f"{run_id}: {len(lat)} live updates at {rate:.1f}/s, latency median "
                      f"{np.median(lat):.1f} ms, max {max(lat):.1f} ms", file=sys.stderr)
            if a.final_screenshot:
                drv.execute_script("document.querySelector('#runs li').click()")
                time.sleep(1.0)
                h = drv.execute_script("return document.documentElement.scrollHeight")
                drv.set_window_size(1500, h + 40)
                time.sleep(0.5)
                drv.save_screenshot(str(a.final_screenshot))
            stats = drv.execute_script("return window.fsiview.errors")
            draw = drv.execute_script("return [window.fsiview.drawMs, window.fsiview.skipped]")
            drv.quit()
    finally:
        drv.quit()
        d.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    lat = np.concatenate([r["latency_ms"] for r in rows])
    emit({"runs": len(rows), "updates": int(lat.size),
          "update_rate_hz": float(np.median([r["rate_hz"] for r in rows if r["updates"] > 1])),
          "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p99_ms": float(np.percentile(lat, 99)),
          "latency_max_ms": float(lat.max()), "page_errors": len(stats),
          "draw_ms_p50": float(np.median(draw[0])), "draw_ms_max": float(np.max(draw[0])),
          "frames_skipped": draw[1],
          "screenshot": str(a.screenshot) if a.screenshot else None})
    return 0


if __name__ == "__main__":
    sys.exit(main())
