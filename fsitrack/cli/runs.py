"""Stored runs: ``runs``, ``show RUN``, ``reconstruct RUN``.  They read the run directories
directly (no daemon needed), as any member of the service's group can; ``reconstruct RUN``
asks the daemon to write the new results (or writes them to ``--out``)."""

from __future__ import annotations

import json
from pathlib import Path

from fsitrack.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_daemon_options,
    client,
    disk_line,
    out,
    quality_lines,
    say,
    store,
    verdict_sentence,
)
from fsitrack.errors import AccessDenied

RUNS_HEADER = ("run", "date (UTC)", "mode", "frames", "status", "verdict", "quality")


def run_row(r: dict) -> tuple[str, ...]:
    """One stored run: id, date (UTC start), mode, frames acquired, status, verdict, then the
    figures that judge it (tracking RMSE where there is a truth, tracking SNR, image SNR)."""
    stop = r.get("stop") or {}
    q = stop.get("quality") or {}
    date = (r.get("start_time") or "?")[:19].replace("T", " ")
    frames = stop.get("frames_acquired", stop.get("frames"))
    figs = []
    if q.get("tracking_rmse_px") is not None:
        figs.append(f"rmse {q['tracking_rmse_px']:.3g} px")
    if q.get("tracking_snr") is not None:
        figs.append(f"track snr {q['tracking_snr']:.0f}")
    if q.get("image_snr_db") is not None:
        figs.append(f"image snr {q['image_snr_db']:.1f} dB")
    verdict = stop.get("verdict") or ("-" if r.get("status") == "open" else "none")
    return (str(r.get("run_id")), date, str(r.get("mode")), "-" if frames is None else str(frames),
            str(r.get("status")), verdict, ", ".join(figs))


def runs_table(runs: list[dict]) -> str:
    rows = [RUNS_HEADER, *(run_row(r) for r in runs)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(RUNS_HEADER))]
    return "\n".join("  ".join(c.rjust(w) if i == 3 else c.ljust(w) for i, (c, w) in
                               enumerate(zip(row, widths, strict=True))).rstrip() for row in rows)


def cmd_runs(a) -> int:
    from fsitrack.io.jsonable import jsonable

    disk = None
    try:
        with client(a) as c:
            runs = c.call("runs.list")
            disk = ((c.call("status") or {}).get("storage") or {}).get("disk")
    except Exception:  # reading the store needs no daemon
        st = store(a)
        runs = [jsonable(r) for r in st.list_runs()]
        disk = st.disk_usage()
    text = runs_table(runs) if runs else "no runs"
    if disk:
        text += "\n" + disk_line(disk)
    out(a, runs, text)
    return EXIT_OK


def cmd_show(a) -> int:
    """The PNG panel (image, edges, trajectory vs truth) of a run's newest results, named."""
    import numpy as np

    from fsitrack.io.results import read_trajectory_csv, render_panel
    from fsitrack.io.runformat import TRUTH, newest_results, read_truth_file

    info = store(a).get(a.run)
    found = newest_results(Path(info.path))
    if found is None:
        say(f"run {a.run} has no results yet; build them with `fsitrack reconstruct {a.run}`")
        return EXIT_FAILED
    version, res = found
    summary = json.loads((res / "summary.json").read_text())
    panel = res / "panel.png"
    if a.out is not None or not panel.exists():
        img, edges = np.load(res / "image.npy"), np.load(res / "edges.npy")
        traj = read_trajectory_csv(res / "trajectory.csv")
        truth = read_truth_file(Path(info.path) / TRUTH)
        n = traj["t_s"].size
        shown = None if truth is None or not summary.get("tracking", True) else \
            {"dx_px": truth["dx_px"][:n], "dy_px": truth["dy_px"][:n]}
        truth_img = np.load(res / "truth_image.npy") if (res / "truth_image.npy").exists() else None
        try:
            panel = render_panel(Path(a.out) if a.out else panel, img, edges, traj, traj["t_s"], summary,
                                 shown, truth_img)
        except PermissionError as e:
            raise AccessDenied.of(e, "drawing the panel", "the run is read-only for this account: "
                                  "give --out FILE.png") from e
    text = [f"{panel} (results version {version}: {res.name}/)", verdict_sentence(summary),
            *quality_lines(summary.get("quality"))]
    out(a, {"panel": str(panel), "results_version": version, "results_dir": str(res), **summary},
        "\n".join(text))
    return EXIT_OK


def reconstruct_run(a) -> int:
    """Rebuild a stored run's results from its raw data (works on interrupted runs): with ``--out``
    into that directory, here; else into a new results version beside the older ones, written by
    the daemon (``runs.reconstruct``: it owns the run directories, a group member only reads them),
    or here when no daemon answers."""
    from fsitrack.errors import DaemonNotRunning
    from fsitrack.io.offline import reconstruct_stored

    doc = None
    if a.out is None:
        try:
            with client(a, timeout=None) as c:
                doc = c.call("runs.reconstruct", run_id=a.run, correct=not a.no_correction)
        except DaemonNotRunning:
            pass
        except ConnectionError as e:  # the daemon went away mid-call (a restart): the raw data is here
            say(f"fsitrack reconstruct: {e} before it answered; reconstructing here")
    if doc is None:
        info = store(a).get(a.run)
        try:
            outdir, summary = reconstruct_stored(info.path, correct=not a.no_correction, out=a.out)
        except PermissionError as e:
            raise AccessDenied.of(e, "writing the results", "start the daemon (it writes into runs) or "
                                  "give --out DIR") from e
        doc = {"run_id": a.run, "out": str(outdir), **summary}
    version = doc.get("results_version")
    out(a, doc, f"{doc['frames_reconstructed']} frames of run {a.run} reconstructed into {doc['out']}/"
        + (f" (results version {version})" if version is not None else "")
        + f"\n{verdict_sentence(doc)}")
    return EXIT_OK


def add_parsers(sub) -> None:
    sp = sub.add_parser("runs", help="list stored runs")
    add_daemon_options(sp)
    sp.set_defaults(func=cmd_runs)

    sp = sub.add_parser("show", help="the PNG panel (image, edges, trajectory vs truth) of a run")
    add_daemon_options(sp)
    sp.add_argument("run")
    sp.add_argument("--out", type=Path, default=None, help="write the panel here instead")
    sp.set_defaults(func=cmd_show)
