"""Commands that talk to the daemon: ``daemon``, ``start``, ``stop``/``abort``, ``status``, ``watch``,
``sim fault``.

Only the daemon's client and the request model are imported here at start-up, so these
commands answer without loading numba, nidaqmx or matplotlib.
"""

from __future__ import annotations

import sys
from pathlib import Path

from fsitrack.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_daemon_options,
    client,
    config,
    disk_line,
    follow,
    out,
    print_json,
    quality_lines,
    socket_path,
    verdict_sentence,
    which_config,
)


def cmd_daemon(a) -> int:
    from fsitrack.daemon.daemon import run_daemon
    from fsitrack.daemon.service import Service

    cfg = config(a.config)
    service = Service(cfg)
    dc = {"socket_path": str(cfg.socket.path), "socket_group": cfg.socket.group,
          "socket_mode": cfg.socket.mode, "max_clients": cfg.socket.max_clients}
    view = None
    if cfg.view is not None:  # [view]: the live view beside the daemon, following its socket
        from fsitrack.view.serve import from_config

        view = from_config(cfg)
        print(f"fsitrack view: {view.start()}", file=sys.stderr, flush=True)
    try:
        return run_daemon(dc, service, log_level=cfg.logging.level.lower())
    finally:
        if view is not None:
            view.stop()


def parse_threshold(text: str | None) -> dict | None:
    if text is None:
        return None
    t = text.strip()
    try:
        if t.endswith("sigma"):
            return {"value": float(t[:-5]), "unit": "sigma"}
        if t.endswith("full"):
            return {"value": float(t[:-4]), "unit": "full"}
        if t.endswith("V"):
            return {"value": float(t[:-1]), "unit": "V"}
    except ValueError:
        pass
    raise ValueError(f"--threshold {text!r}: give volts like 0.2V, noise multiples like 5sigma or a "
                     f"fraction of the full-entry signal like 0.98full (`fsitrack level` shows them)")


def parse_stage(text: str | None) -> dict | None:
    """``kind:start_mm:end_mm:speed_mm_s[:legs]``, e.g. ``single_pass:0:90:200``."""
    if text is None:
        return None
    parts = text.split(":")
    if parts[0] == "none":
        return {"kind": "none"}
    if len(parts) not in (4, 5):
        raise ValueError(f"--stage {text!r}: use kind:start_mm:end_mm:speed_mm_s[:legs]")
    try:
        d = {"kind": parts[0], "start_mm": float(parts[1]), "end_mm": float(parts[2]),
             "speed_mm_s": float(parts[3])}
        if len(parts) == 5:
            d["legs"] = int(parts[4])
    except ValueError:
        raise ValueError(f"--stage {text!r}: start_mm, end_mm and speed_mm_s must be numbers, "
                         f"legs a whole number") from None
    return d


def run_params(a) -> dict:
    """``run.start``'s parameters from the command line (the daemon validates them)."""
    p = {k: getattr(a, k) for k in ("mode", "frames", "steps", "sampling") if getattr(a, k) is not None}
    thr = parse_threshold(a.threshold)
    if thr:
        p["threshold"] = thr
    st = parse_stage(a.stage)
    if st:
        p["stage"] = st
    meta = {k: getattr(a, k) for k in ("sample", "operator", "notes") if getattr(a, k)}
    if meta:
        p["metadata"] = meta
    return p


def cmd_start(a) -> int:
    with client(a, timeout=180.0) as c:
        r = c.call("run.start", **run_params(a))
    out(a, r, f"run {r['run_id']} started ({r['mode']}, {r['frames']} frames); "
              f"follow it with `fsitrack watch`")
    return EXIT_OK


def cmd_stop(a) -> int:
    """Stop (or abort) the run, wait for it to close and print how it closed and its verdict."""
    with client(a, timeout=None) as c:
        events = c.subscribe()  # before the request: the run's close cannot be missed
        r = c.call("run.abort" if a.command == "abort" else "run.stop")
        run_id = r.get("aborting") or r.get("stopping")
        text = (f"aborting run {run_id}: the devices stop now, every sample acquired so far is kept"
                if a.command == "abort" else
                f"stopping run {run_id}: it finishes the frame in hand, stores everything and closes as "
                f"stopped")
        if not a.json:
            print(text, flush=True)
        closed = next((ev for ev in events if ev.get("kind") == "run_closed"), None)
    if a.json:
        print_json({**r, "closed": closed})
    elif closed is None:
        print("the daemon closed the connection before the run closed; `fsitrack status` shows it")
    else:
        print(closed_text(closed))
    return EXIT_OK


def closed_text(closed: dict) -> str:
    """How a run closed, its verdict sentence and its quality figures (``watch``, ``stop``)."""
    lines = [f"run {closed['run_id']}: {closed['status']} ({closed['reason']})", verdict_sentence(closed)]
    if "quality" in closed:
        lines += [f"  {line}" for line in quality_lines(closed.get("quality"))]
    return "\n".join(lines)


def cmd_status(a) -> int:
    path, how = which_config(a)
    with client(a) as c:
        s = c.call("status")
    s = {**s, "client_config": {"path": str(path), "how": how, "socket": socket_path(a)}}
    text = [f"state: {s['state']}" + (f"  run {s['run_id']}" if s.get("run_id") else ""),
            f"config: {path} ({how}), socket {socket_path(a)}"]
    if s["state"] != "idle":
        text.append(f"frames: {s['frames_done']}/{s['frames_total']}  rate {s['rate_hz']:.0f} frames/s"
                    + (f"  position ({s['position_px'][0]:.1f}, {s['position_px'][1]:.1f}) px"
                       if s.get("position_px") and None not in s["position_px"] else ""))
    for name, d in (s.get("devices") or {}).items():
        text.append(f"{name}: {d.get('kind')} {'ok' if d.get('ok') else 'NOT OK: ' + str(d.get('error'))}")
    if s.get("last_result"):
        lr = s["last_result"]
        text.append(f"last run {lr['run_id']}: {lr['status']} ({lr['reason']}); {verdict_sentence(lr)}")
    disk = (s.get("storage") or {}).get("disk")
    if disk:
        text.append(disk_line(disk))
    out(a, s, "\n".join(text))
    return EXIT_OK


def closed_ok(closed: dict | None) -> bool:
    return bool(closed) and closed["status"] in ("success", "stopped")


def cmd_watch(a) -> int:
    """Live progress until the run ends; exit 0 if it succeeded, 1 otherwise."""
    with client(a, timeout=None) as c:
        s = c.call("status")
        if s["state"] == "idle":
            last = s.get("last_result")
            if last is None:
                out(a, {"state": "idle"}, "no run in progress")
                return EXIT_OK
            # the run ended before we looked: report how it closed
            out(a, last, closed_text(last))
            return EXIT_OK if closed_ok(last) else EXIT_FAILED
        closed = follow(c.subscribe(), show=not a.json, total=s["frames_total"],
                        on_event=print_json if a.json else None)  # --json: one line per update
    if closed is None:
        out(a, {"error": "the daemon closed the connection"}, "the daemon closed the connection")
        return EXIT_FAILED
    if not a.json:  # under --json the run_closed event was the last line
        print(closed_text(closed))
    return EXIT_OK if closed_ok(closed) else EXIT_FAILED


def level_text(r: dict) -> str:
    """``fsitrack level``'s answer as sentences."""
    mv = 1e3
    where = f" (stage at {r['background_mm']:.2f} mm)" if r.get("background_mm") is not None else ""
    lines = [f"photodiode with every mirror of the window on (the armed pattern), "
             f"{r['samples']} samples at {r['sample_rate_hz'] / 1e3:g} kS/s:",
             f"  background  {r['background_v']:.4f} V{where}, noise sigma {r['noise_v'] * mv:.3f} mV"]
    if r.get("full_entry_v") is not None:
        lines.append(f"  in view     {r['in_view_v']:.4f} V (stage at {r['in_view_mm']:.2f} mm): full entry "
                     f"{r['full_entry_v']:+.4f} V = {r['in_view_sigma']:.0f} sigma")
    else:
        lines.append("  in view     not measured: give --in-view-mm MM, a stage position with the object "
                     "wholly in view")
        if r.get("full_entry_used_v") is not None:
            lines.append(f"  full entry  {r['full_entry_used_v']:+.4f} V ({r.get('full_entry_source')})")
    sug = r["suggested"]
    lines.append("suggested thresholds (fsitrack start --mode monitor --threshold ...):")
    if sug.get("full"):
        f = sug["full"]
        lines.append(f"  {f['threshold']:<9} {f['volts']:.4f} V: fires {f['fires']}")
    s = sug["sigma"]
    frac = f" = {100 * s['fraction_of_full']:.2f} % of full entry" if "fraction_of_full" in s else ""
    lines.append(f"  {s['threshold']:<9} {s['volts']:.4f} V{frac}: fires {s['fires']}")
    return "\n".join(lines)


def cmd_level(a) -> int:
    """The live photodiode level with the constant pattern, through the daemon (its rig lease)."""
    params = {k: getattr(a, k) for k in ("in_view_mm", "background_mm", "seconds")
              if getattr(a, k) is not None}
    with client(a, timeout=120.0) as c:
        r = c.call("level", **params)
    out(a, r, level_text(r))
    return EXIT_OK


def cmd_sim_fault(a) -> int:
    """Arm a device fault for the next run on a simulated daemon (or list what can be armed)."""
    if a.name is not None and a.phase is None:
        from fsitrack.sim.faults import PHASES

        raise ValueError("fsitrack sim fault NAME needs --phase: " + ", ".join(PHASES))
    params = {"clear": True} if a.clear else {}
    if a.name is not None:
        params.update(fault=a.name, phase=a.phase)
    with client(a) as c:
        r = c.call("sim.fault", **params)
    if a.name is not None:
        text = f"armed {a.name} at {a.phase} for the next run"
    else:
        text = "\n".join(f"{f['fault']:<14} {f['device']:<6} {','.join(f['phases']):<40} {f['what']}"
                         for f in r["faults"])
        armed = r.get("armed")
        text += "\narmed: " + (f"{armed['fault']} at {armed['phase']}" if armed else "nothing")
        last = r.get("last")
        if last:
            seen = "; ".join(last["injected"]) or "the run never reached the phase"
            text += (f"\nlast: {last['fault']} at {last['phase']} in run {last['run_id']} "
                     f"({last['status']}): {seen}")
    out(a, r, text)
    return EXIT_OK


def add_parsers(sub) -> None:
    sp = sub.add_parser("daemon", help="run the acquisition service in the foreground")
    sp.add_argument("--config", type=Path, default=None)
    sp.set_defaults(func=cmd_daemon)

    sp = sub.add_parser("start", help="start a run on the daemon")
    add_daemon_options(sp)
    sp.add_argument("--mode", choices=("fsi", "track", "monitor"))
    sp.add_argument("--frames", type=int)
    sp.add_argument("--steps", type=int, choices=(3, 4))
    sp.add_argument("--sampling", choices=("sequential", "interval"))
    sp.add_argument("--threshold", help="entry threshold: volts (0.2V), noise multiples (5sigma) or a "
                                        "fraction of the full-entry signal (0.98full: the object wholly "
                                        "in view); see `fsitrack level`")
    sp.add_argument("--stage", help="stage program kind:start_mm:end_mm:speed_mm_s[:legs] or none")
    sp.add_argument("--sample")
    sp.add_argument("--operator")
    sp.add_argument("--notes")
    sp.set_defaults(func=cmd_start)

    for name, helptext in (("stop", "stop the run gracefully (finish the frame, flush, close)"),
                           ("abort", "abort the run now (data kept)")):
        sp = sub.add_parser(name, help=helptext)
        add_daemon_options(sp)
        sp.set_defaults(func=cmd_stop)

    sp = sub.add_parser("status", help="daemon, devices and run state")
    add_daemon_options(sp)
    sp.set_defaults(func=cmd_status)

    sp = sub.add_parser("watch", help="live progress of the run; exits when it ends")
    add_daemon_options(sp)
    sp.set_defaults(func=cmd_watch)

    sp = sub.add_parser("level", help="the photodiode level with the armed pattern: background, noise, "
                                      "the object in view; suggested thresholds")
    add_daemon_options(sp)
    sp.add_argument("--in-view-mm", type=float, default=None,
                    help="a stage position with the object wholly in view (default: where the rig knows "
                         "one; the simulated bench does)")
    sp.add_argument("--background-mm", type=float, default=None,
                    help="a stage position with the object out of view (default: where the stage is)")
    sp.add_argument("--seconds", type=float, default=None, help="seconds averaged at each position (0.1)")
    sp.set_defaults(func=cmd_level)

    from fsitrack.sim.faults import PHASES  # a table of names: cheap to import

    sp = sub.add_parser("sim", help="the simulated bench: rehearse device faults on a sim daemon")
    ssub = sp.add_subparsers(dest="sim_command", required=True)
    fp = ssub.add_parser("fault", help="arm a device fault for the next run (no NAME: what can be armed)")
    add_daemon_options(fp)
    fp.add_argument("name", nargs="?", default=None, help="e.g. dmd_unplug, daq_removed, stage_silent")
    fp.add_argument("--phase", choices=PHASES, default=None)
    fp.add_argument("--clear", action="store_true", help="disarm what is armed")
    fp.set_defaults(func=cmd_sim_fault)
