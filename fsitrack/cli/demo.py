"""``fsitrack demo``: the whole system on the simulated bench, in one process.

Starts the daemon in-process with the default configuration (the embedded
simulated bench), then, as a client over the control socket, runs one
*monitor* run in which the stage carries the object through the FOV: the
background is recorded, the entry threshold fires, the object is tracked and
imaged until it leaves.  Prints the run's verdict and quality figures, the tracking RMSE
against the stage's logged truth, PSNR/SSIM against the scene's truth, and where the
pictures are; exits 0 only when the verdict is ``success``.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
from pathlib import Path

from fsitrack.cli.common import EXIT_FAILED, EXIT_OK, follow, quality_lines, say, verdict_sentence

#: The demo's run: the paper's second experiment in miniature, as the shipped configuration's
#: ``[run_defaults.monitor]`` writes it down (configs/sim.toml: 3-step, interval sampling, the
#: stage at 20 cm/s through the FOV, the entry at ``0.98full``, so the run starts once the
#: object is wholly in view, and ends once it starts to leave: its signal under 95 % of that).
DEMO_RUN = {"mode": "monitor",
            "metadata": {"sample": "cameraman (scikit-image)", "operator": "fsitrack demo",
                         "notes": "monitor run on the simulated bench"}}


def run_demo(a) -> int:
    from fsitrack.config import default_config_path, load_config
    from fsitrack.daemon.client import Client
    from fsitrack.daemon.daemon import Daemon
    from fsitrack.daemon.logs import configure_logging
    from fsitrack.daemon.service import Service
    from fsitrack.io.runformat import newest_results

    out = Path(a.out).resolve()
    state = out / "state"
    base = load_config(default_config_path())
    sock = state / "control.sock"
    if len(str(sock)) > 100:  # AF_UNIX path limit
        import tempfile

        sock = Path(tempfile.mkdtemp(prefix="fsitrack-")) / "control.sock"
    cfg = base.model_copy(update={"state_dir": state,
                                  "socket": base.socket.model_copy(update={"path": sock})})
    view = None
    if getattr(a, "view", False):  # a run to watch: the bench in wall-clock time, not as fast as it can
        cfg = cfg.model_copy(update={"bench": cfg.bench.model_copy(update={"clock": "realtime"})})
    state.mkdir(parents=True, exist_ok=True)
    configure_logging("warning")
    say(f"fsitrack demo: daemon on the simulated bench, state in {state}")
    service = Service(cfg)
    daemon = Daemon({"socket_path": str(sock), "socket_mode": "0600"}, service)
    t = threading.Thread(target=daemon.run, kwargs={"install_signals": False}, daemon=True)
    t.start()
    if not daemon.ready.wait(120):
        say("fsitrack demo: the daemon did not become ready")
        return EXIT_FAILED
    if getattr(a, "view", False):
        from fsitrack.view.serve import ViewThread

        view = ViewThread(str(sock), port=0)
        print(f"fsitrack view: {view.start()}", flush=True)
        if sys.stdin.isatty():
            input("open it, then press Enter to start the run ")
    try:
        params = dict(DEMO_RUN)
        with Client(sock, timeout=None) as c:
            status = c.call("status")
            bad = [k for k, d in status["devices"].items() if not d.get("ok")]
            if bad:
                say(f"fsitrack demo: devices not answering: {bad}")
                return EXIT_FAILED
            run_id = c.call("run.start", **params)["run_id"]
            say(f"run {run_id}: monitor, waiting for the object ...")
            closed = follow(c.subscribe(), show=not a.json)
        if closed is None:
            say("fsitrack demo: the daemon closed the connection before the run ended")
            return EXIT_FAILED
        run_dir = Path(service.store.get(run_id).path)
    finally:
        if view is not None and sys.stdin.isatty():
            with contextlib.suppress(EOFError, KeyboardInterrupt):
                input(f"the results stay on {view.url}; press Enter to end the demo ")
        if view is not None:
            view.stop()
        daemon.request_stop("demo done")
        t.join(60)
    found = newest_results(run_dir)
    summary = json.loads((found[1] / "summary.json").read_text()) if found else {}
    res = found[1] if found else run_dir / "results"
    q = closed.get("quality") or summary.get("quality") or {}
    doc = {"run_id": run_id, "status": closed["status"], "reason": closed["reason"],
           "verdict": closed.get("verdict"), "verdict_reasons": closed.get("verdict_reasons") or [],
           "quality": q, "trigger_latency_s": closed.get("trigger_latency_s"),
           "frames_acquired": closed.get("frames_acquired"),
           "frames_reconstructed": summary.get("frames_reconstructed"),
           "tracking_rmse_px": summary.get("tracking_rmse_px"), "run_dir": str(run_dir)}
    if q.get("psnr_db") is not None:  # against the bench's truth image (results/truth_image.npy)
        doc.update(psnr_db=q["psnr_db"], ssim=q["ssim"])
    doc["pictures"] = {name: str(res / name) for name in
                       ("panel.png", "image.png", "edges.png", "trajectory.png") if (res / name).exists()}
    if a.json:
        print(json.dumps(doc, sort_keys=True))
    else:
        print(f"run {doc['run_id']}: {doc['status']} ({doc['reason']})")
        print(f"  {verdict_sentence(doc)}")
        if doc.get("trigger_latency_s") is not None:
            ms = doc["trigger_latency_s"] * 1e3
            print(f"  trigger latency {ms:.2f} ms (threshold crossing -> first pattern)")
        print(f"  frames: {doc['frames_acquired']} acquired, {doc['frames_reconstructed']} while in view")
        for line in quality_lines(q):  # tracking RMSE vs the stage's truth, PSNR/SSIM vs the scene's
            print(f"  {line}")
        for name, p in doc["pictures"].items():
            print(f"  {name}: {p}")
    # exit 0 only for good data: a run that ended but whose tracking cannot be trusted is no success
    return EXIT_OK if doc["verdict"] == "success" else EXIT_FAILED


def add_parsers(sub) -> None:
    sp = sub.add_parser("demo", help="the whole system on the simulated bench: one monitor run")
    sp.add_argument("--out", type=Path, default=Path("fsitrack-out/demo"))
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--view", action="store_true",
                    help="serve the live view of the run (bench on its realtime clock) and print its URL")
    sp.set_defaults(func=run_demo)


__all__ = ["DEMO_RUN", "add_parsers", "run_demo"]
