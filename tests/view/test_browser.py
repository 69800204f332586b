"""The live view in a real browser: headless Chromium (Debian's) on the page of a view server
following a sim daemon child whose bench runs on the realtime clock (a 2000-frame run takes
1 s of wall time, so the page sees about ten snapshots).

Marked ``browser`` (and ``slow``): they skip, saying why, without chromium and chromium-driver.
The page exposes what it drew as ``window.fsiview`` (app.js); the tests read it and the
canvases' pixels, and compare with the run's files.
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest
from harness import DaemonProcess
from view_harness import ViewThread, sim_config

pytestmark = [pytest.mark.browser, pytest.mark.slow]

WAIT = 120.0  # failure guard for every wait, not a threshold
#: the final canvas holds results/image.npy sent as float32: equal to within float32 rounding
TOL = 2 ** -23  # relative to the image's largest magnitude

TRACK = {"mode": "track", "frames": 2000,
         "stage": {"kind": "single_pass", "start_mm": 0.0, "end_mm": 30.0, "speed_mm_s": 30.0}}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("view")
    cfg = sim_config(tmp)
    r = {"cfg": cfg, "daemon": DaemonProcess(cfg)}
    try:
        with ViewThread(r["daemon"].socket) as v:
            r["view"] = v
            yield r
    finally:
        r["daemon"].stop()  # the restart test leaves its own


def until(drv, js: str, what: str, timeout: float = WAIT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = drv.execute_script(js)
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}: {js}; page errors: "
                         f"{drv.execute_script('return window.fsiview && window.fsiview.errors')}")


def load(drv, url: str, timeout: float = WAIT) -> None:
    """``url`` loaded with the page's script running (``window.fsiview``): a server that came up a
    moment late gives Chromium's error page, which never runs it, so that is loaded again."""
    deadline = time.monotonic() + timeout
    while True:
        drv.get(url)
        if drv.execute_script("return !!window.fsiview"):
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"{url} never ran the page's script: "
                                 f"{drv.execute_script('return document.body && document.body.innerText')!r}")
        time.sleep(0.2)


def open_page(drv, v):
    load(drv, v.url)
    until(drv, "return window.fsiview && window.fsiview.connected && window.fsiview.daemonUp", "the page")


def test_the_image_grows_live_and_ends_as_the_runs_image(rig, browser):
    d, v = rig["daemon"], rig["view"]
    open_page(browser, v)
    run_id = d.call("run.start", **TRACK)["run_id"]
    until(browser, f"return window.fsiview.result && window.fsiview.result.run_id === '{run_id}' "
                   "&& window.fsiview.images.image && window.fsiview.images.image.kind === 'final_image'",
          "the run's final image")
    view = browser.execute_script(
        "const v = window.fsiview; return {drawn: v.drawn, lat: v.latencies, times: v.frameTimes, "
        "traj_live: v.traj.length, plotted: v.trajPlotted, rows: v.images.image.rows, "
        "cols: v.images.image.cols, px: Array.from(v.images.image.pixels), "
        "result: v.result, verdict: document.getElementById('verdict').textContent, "
        "title: document.getElementById('image-title').textContent}")
    info = d.call("runs.get", run_id=run_id)
    img = np.load(f"{info['path']}/results/image.npy")

    live = [x for x in view["drawn"] if not x["final"]]
    assert len({x["sum"] for x in live}) >= 3, live  # the canvas changed over the run
    assert len({x["seq"] for x in live}) == len(live)  # one draw per snapshot
    final = np.asarray(view["px"], dtype=np.float64).reshape(view["rows"], view["cols"])
    assert final.shape == img.shape
    np.testing.assert_allclose(final, img, rtol=0, atol=TOL * np.abs(img).max())
    assert "results/image.npy" in view["title"]

    # the canvas shows it: the brightest pixel is the colour map's top (gray: white), the darkest its bottom
    iy, ix = np.unravel_index(np.argmax(img), img.shape)
    jy, jx = np.unravel_index(np.argmin(img), img.shape)
    scale = 384 / img.shape[1]
    rgba = browser.execute_script(
        "const c = document.getElementById('image').getContext('2d'), s = arguments[4];"
        "const at = (x, y) => Array.from(c.getImageData(Math.floor((x + .5) * s), "
        "                                               Math.floor((y + .5) * s), 1, 1).data);"
        "return [at(arguments[0], arguments[1]), at(arguments[2], arguments[3])]",
        int(ix), int(iy), int(jx), int(jy), scale)
    assert rgba == [[255, 255, 255, 255], [0, 0, 0, 255]], rgba

    # the trajectory plot holds every frame of results/trajectory.csv, and the truth beside it
    rows = np.loadtxt(f"{info['path']}/results/trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    summary = json.loads(open(f"{info['path']}/results/summary.json").read())
    assert view["plotted"] == rows.shape[0] == summary["frames_reconstructed"] > 0
    np.testing.assert_allclose(view["result"]["trajectory"]["dx_px"], rows[:, 4])
    assert view["result"]["truth"] is not None and len(view["result"]["truth"]["dx_px"]) == rows.shape[0]
    assert view["traj_live"] >= 3  # and it grew live, one point per snapshot
    assert "success" in view["verdict"]

    lat = np.asarray(view["lat"])
    t = np.asarray([x for x, dr in zip(view["times"], view["drawn"], strict=True) if not dr["final"]])
    rate = (len(t) - 1) / ((t[-1] - t[0]) / 1e3)
    print(f"\nview: {len(t)} live updates at {rate:.1f}/s; snapshot-to-pixel latency "
          f"median {np.median(lat):.1f} ms, max {lat.max():.1f} ms")
    assert lat.size == len(live) and np.all(lat > 0)


def test_a_failed_runs_reason_shows(rig, browser):
    d, v = rig["daemon"], rig["view"]
    open_page(browser, v)
    d.call("sim.fault", fault="daq_removed", phase="acquiring")
    run_id = d.call("run.start", **TRACK)["run_id"]
    verdict = until(browser, f"const v = window.fsiview; return v.result && v.result.run_id === '{run_id}' "
                             "&& document.getElementById('verdict').textContent", "the failed run's verdict")
    stop = d.call("runs.get", run_id=run_id)["stop"]
    assert stop["status"] == "failed"
    assert "failed" in verdict and stop["reason"] in verdict, (verdict, stop["reason"])
    assert browser.execute_script("return document.getElementById('verdict').className") == "verdict failed"


def test_the_page_reconnects_after_the_daemon_restarts(rig, browser):
    d, v = rig["daemon"], rig["view"]
    open_page(browser, v)
    assert d.stop(signal.SIGTERM) == 0
    until(browser, "return window.fsiview.daemonUp === false && "
                   "document.getElementById('daemon').textContent.startsWith('daemon: down')", "daemon: down")
    d2 = rig["daemon"] = DaemonProcess(rig["cfg"])
    until(browser, "return window.fsiview.daemonUp === true && "
                   "document.getElementById('daemon').textContent === 'daemon: up'", "daemon: up again")
    n = browser.execute_script("return window.fsiview.updates")
    run_id = d2.call("run.start", **TRACK)["run_id"]
    until(browser, f"return window.fsiview.result && window.fsiview.result.run_id === '{run_id}'",
          "the new run")
    assert browser.execute_script("return window.fsiview.updates") > n + 2


def test_a_page_of_the_daemons_own_view_reconnects_by_itself_when_the_daemon_restarts(tmp_path, browser):
    """The daemon serving the view (``[view]``): a restart takes the page's server away too; the
    page reconnects to the new one (same port, same token from view.token) without a reload."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = sim_config(tmp_path, M=32, extra=f"\n[view]\nport = {port}\n")
    d = DaemonProcess(cfg)
    try:
        token = (tmp_path / "state" / "view.token").read_text().strip()
        load(browser, f"http://127.0.0.1:{port}/?token={token}")
        until(browser, "return window.fsiview.connected && window.fsiview.daemonUp", "the page")
        browser.execute_script("window.fsiview.marker = 'same page'")
        assert d.stop(signal.SIGTERM) == 0
        until(browser, "return !window.fsiview.connected", "the page to see its server gone")
        d = DaemonProcess(cfg)
        until(browser, "return window.fsiview.connected && window.fsiview.connects >= 2 && "
                       "window.fsiview.daemonUp", "the page to reconnect")
        assert browser.execute_script("return window.fsiview.marker") == "same page"  # no reload
        run_id = d.call("run.start", mode="track", frames=200)["run_id"]
        until(browser, f"return window.fsiview.result && window.fsiview.result.run_id === '{run_id}'",
              "the run after the restart")
    finally:
        d.stop()


def test_the_armed_photodiode_stream_shows_live_with_its_level_and_threshold(rig, browser):
    """A monitor run armed (its threshold out of reach): the photodiode plot follows the daemon's
    snapshots of the armed stream, with the background level and the threshold lines; aborted."""
    d, v = rig["daemon"], rig["view"]
    open_page(browser, v)
    run_id = d.call("run.start", mode="monitor", frames=200, steps=3, arm_timeout_s=600.0,
                    threshold={"value": 5.0, "unit": "V", "consecutive": 20},
                    stage={"kind": "none"})["run_id"]
    first = until(browser, f"const v = window.fsiview; return v.runId === '{run_id}' && v.pd && v.pd.live "
                           "&& v.snapshot.state === 'armed' && v.snapshot.monitor.level_v !== null && v.pd",
                  "the live armed stream")
    later = until(browser, f"const p = window.fsiview.pd; return p.end > {first['end']} && p.live && p",
                  "it to move on")
    got = browser.execute_script(
        "const v = window.fsiview, c = document.getElementById('pd');"
        "const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
        "let blue = 0, red = 0;"
        "for (let i = 0; i < d.length; i += 4) { if (d[i+2] > 150 && d[i] < 80) blue++;"
        "  if (d[i] > 150 && d[i+1] < 90 && d[i+2] < 90) red++; }"
        "return {blue, red, mon: v.snapshot.monitor, pd: v.pd,"
        "        note: document.getElementById('pd-note').textContent}")
    d.call("run.abort")
    until(browser, f"const v = window.fsiview; return v.result && v.result.run_id === '{run_id}'",
          "the aborted run")
    mon = got["mon"]
    assert later["cross"] is None
    assert got["pd"]["bins"] == len(mon["min_v"]) > 0 and got["pd"]["end"] == mon["end_index"]  # drawn
    assert mon["threshold_v"] == 5.0 and mon["level_v"] is not None
    assert got["blue"] > 50, got  # the stream's envelope is drawn ...
    assert got["red"] > 50, got  # ... and the threshold lines
    assert "armed, waiting for the object" in got["note"], got["note"]


def test_the_verdict_its_reasons_and_the_quality_figures_show_with_the_export_link(rig, browser):
    """A run whose record has ``verdict``, ``verdict_reasons`` and ``quality`` (summary.json):
    the result card and the past run's panel show them; a record without them shows its status,
    its ``degraded`` flag and its reason.  The panel links the run's HDF5 export, which downloads."""
    d = rig["daemon"]
    run_id = d.call("run.start", mode="track", frames=200)["run_id"]
    while (d.call("status")["last_result"] or {}).get("run_id") != run_id:
        time.sleep(0.05)
    path = d.call("runs.get", run_id=run_id)["path"]
    summary_path = f"{path}/results/summary.json"
    summary = json.loads(open(summary_path).read())

    def page():  # a new view server: its feed reads the last run's files again
        with ViewThread(d.socket) as v:
            open_page(browser, v)
            until(browser, f"return window.fsiview.result && window.fsiview.result.run_id === '{run_id}'",
                  "the last run's result")
            card = browser.execute_script(
                "return {verdict: document.getElementById('verdict').textContent,"
                " cls: document.getElementById('verdict').className,"
                " reasons: [...document.querySelectorAll('#verdict-reasons li')].map(x => x.textContent),"
                " figures: [...document.querySelectorAll('#figures tr')].map(tr => [tr.cells[0].textContent,"
                "   tr.cells[1].textContent]),"
                " links: [...document.querySelectorAll('#files a')].map(a => a.getAttribute('href'))}")
            until(browser, f"return document.querySelector('#runs li[data-run-id=\"{run_id}\"]')",
                  "the runs list")
            browser.execute_script(f"document.querySelector('#runs li[data-run-id=\"{run_id}\"]').click()")
            panel = until(browser, f"const p = window.fsiview.panel; return p && p.runId === '{run_id}' && p",
                          "the run's panel")
            export = browser.execute_script(
                "const a = [...document.querySelectorAll('#run-panel a.export')][0];"
                "return fetch(a.href).then(async r => [r.status, r.headers.get('content-type'),"
                " new Uint8Array(await r.arrayBuffer()).slice(0, 8).join(',')])")
        return card, panel, export

    # a record without a verdict (a run stored before verdicts): its status, the degraded flag and
    # the reason; the past run's panel reads the files (the card has the daemon's verdict in memory)
    stop_path = f"{path}/stop.json"
    stop = json.loads(open(stop_path).read())

    def bare(doc: dict) -> dict:
        return {k: v for k, v in doc.items() if k not in ("verdict", "verdict_reasons", "quality")}

    open(summary_path, "w").write(json.dumps({**bare(summary), "degraded": "stage position log has gaps"}))
    open(stop_path, "w").write(json.dumps(bare(stop)))
    try:
        _, panel, _ = page()
    finally:
        open(stop_path, "w").write(json.dumps(stop))
    assert panel["verdict"].startswith(f"{run_id}: degraded (run success)"), panel
    assert panel["reasons"] == ["degraded: stage position log has gaps"], panel

    quality = {"frames": 200, "tracking_rmse_px": 0.2345, "tracking_snr_db": 31.5, "image_snr_db": 18.25}
    reasons = ["the tracking SNR is 31.5 dB", "image SNR 18.2 dB is under the 20 dB a success needs"]
    open(summary_path, "w").write(json.dumps({**summary, "verdict": "degraded", "verdict_reasons": reasons,
                                              "quality": quality}))
    try:
        card, panel, export = page()
    finally:
        open(summary_path, "w").write(json.dumps(summary))
    for shown in (card, panel):
        assert shown["verdict"].startswith(f"{run_id}: degraded (run success)"), shown
        assert shown["reasons"] == reasons, shown
        figs = dict(shown["figures"])
        assert figs["frames"] == "200" and figs["tracking RMSE"] == "0.2345 px", figs
        assert figs["tracking SNR"] == "31.50 dB" and figs["image SNR"] == "18.25 dB", figs
    assert card["cls"] == "verdict degraded"
    href = f"/runs/{run_id}/export.h5?token="
    assert any(h.startswith(href) for h in card["links"]), card["links"]
    assert any(h.startswith(href) for h in panel["links"]), panel["links"]
    assert export[0] == 200 and export[1] == "application/x-hdf5", export
    assert export[2] == "137,72,68,70,13,10,26,10", export  # the HDF5 signature
