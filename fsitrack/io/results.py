"""Writing a reconstruction's results: arrays, trajectory CSV, pictures and summary.

Every run and every reconstruction leaves pictures a person can open:
``image.png``, ``edges.png``, ``trajectory.png`` (against the truth when it
is known) and ``panel.png`` (all three), beside ``image.npy``, ``edges.npy``, ``trajectory.csv`` and
``summary.json``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .atomic import Share, atomic_write
from .jsonable import json_default

TRAJECTORY_HEADER = ("frame", "t_s", "x_px", "y_px", "dx_px", "dy_px")
#: Columns written after the raw ones when the trajectory has them (RTS-smoothed
#: displacement, :mod:`fsitrack.kalman`).
SMOOTHED_COLUMNS = ("dx_smooth_px", "dy_smooth_px")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def write_json(path: str | os.PathLike, doc: Mapping, share: Share | None = None) -> Path:
    """Write JSON atomically and durably (:func:`fsitrack.io.atomic.atomic_write`; ``share``: the
    mode and group a run's files get)."""

    def dump(f) -> None:
        json.dump(doc, f, indent=2, sort_keys=True, default=json_default)
        f.write("\n")

    return atomic_write(path, dump, binary=False, share=share)




def write_trajectory_csv(path: str | os.PathLike, traj: Mapping[str, np.ndarray], t_s: np.ndarray) -> Path:
    """``frame,t_s,x_px,y_px,dx_px,dy_px`` (raw, paper Eq. 4-7), then
    ``dx_smooth_px,dy_smooth_px`` when ``traj`` has them; one row per frame in order."""
    path = Path(path)
    header = TRAJECTORY_HEADER + tuple(k for k in SMOOTHED_COLUMNS if k in traj)
    cols = [np.asarray(traj["frame"]), np.asarray(t_s)] + [np.asarray(traj[k]) for k in header[2:]]
    data = np.column_stack(cols) if cols[0].size else np.empty((0, len(header)))
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="",
               fmt=["%d", "%.9f"] + ["%.6f"] * (len(header) - 2))
    return path


def read_trajectory_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Inverse of :func:`write_trajectory_csv` (the columns its header names)."""
    with open(path) as f:
        header = f.readline().strip().split(",")
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if a.size == 0:
        a = np.empty((0, len(header)))
    return {k: a[:, i] for i, k in enumerate(header)}


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Lay out, write and close a figure (every picture fsitrack writes ends here)."""
    plt = _plt()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def _image_axes(fig, ax, img: np.ndarray, title: str, cmap: str) -> None:
    im = ax.imshow(img, cmap=cmap, interpolation="nearest")
    ax.set_title(title)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)


def _trajectory_axes(axes, t_s, traj, truth) -> None:
    """dx, dy against time (raw, smoothed when present, the truth when given); a third axis,
    when given with the truth, gets the errors against the truth."""
    for ax, key, label in ((axes[0], "dx_px", "dx (px)"), (axes[1], "dy_px", "dy (px)")):
        if truth is not None and key in truth:
            ax.plot(truth.get("t_s", t_s), truth[key], color="0.6", lw=3, label="stage truth")
        ax.plot(t_s, traj[key], lw=0.6, label="tracked (raw)")
        skey = key.replace("_px", "_smooth_px")
        if skey in traj:
            ax.plot(t_s, traj[skey], lw=1.2, color="C3", label="smoothed (RTS)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if len(axes) > 2 and truth is not None:
        ax = axes[2]
        for key, c in (("dx_px", "C0"), ("dy_px", "C1")):
            err = np.asarray(traj[key]) - np.asarray(truth[key])
            rms = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
            ax.plot(t_s, err, lw=0.5, color=c, alpha=0.6, label=f"{key[:2]} raw (rms {rms:.3f} px)")
            skey = key.replace("_px", "_smooth_px")
            if skey in traj:
                serr = np.asarray(traj[skey]) - np.asarray(truth[key])
                srms = float(np.sqrt(np.mean(serr**2))) if serr.size else float("nan")
                ax.plot(t_s, serr, lw=1.4, color=c, label=f"{key[:2]} smoothed (rms {srms:.3f} px)")
        ax.axhline(0.0, color="0.4", lw=0.6)
        ax.set_ylabel("error vs truth (px)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7, ncol=2)
    axes[0].legend(loc="best")
    axes[-1].set_xlabel("t (s)")


def save_image_png(path: str | os.PathLike, img: np.ndarray, title: str, cmap: str = "gray") -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.2, 4.2), dpi=110)
    _image_axes(fig, ax, img, title, cmap)
    return save_figure(fig, path)


def save_trajectory_png(
    path: str | os.PathLike,
    t_s: np.ndarray,
    traj: Mapping[str, np.ndarray],
    truth: Mapping[str, np.ndarray] | None = None,
    title: str = "Tracked displacement",
) -> Path:
    """Displacement in x and y against time; with the truth, a third panel of the errors."""
    plt = _plt()
    has_truth = truth is not None and all(k in truth for k in ("dx_px", "dy_px"))
    fig, axes = plt.subplots(3 if has_truth else 2, 1, figsize=(6.4, 7.0 if has_truth else 4.8),
                             dpi=110, sharex=True)
    _trajectory_axes(axes, t_s, traj, truth)
    axes[0].set_title(title)
    return save_figure(fig, path)


def render_panel(
    path: str | os.PathLike,
    image: np.ndarray,
    edges: np.ndarray,
    traj: Mapping[str, np.ndarray],
    t_s: np.ndarray,
    summary: Mapping,
    truth: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """One picture of a reconstruction: image, edges, and (for a tracking plan) the tracked
    displacement against the stage's truth, titled with the run and its tracking RMSE.

    The one panel: written with every run's results, by ``fsitrack show`` and by the demo."""
    plt = _plt()
    tracking = bool(summary.get("tracking", True))
    fig = plt.figure(figsize=(15, 4.6), dpi=100)
    grid = fig.add_gridspec(2, 3) if tracking else fig.add_gridspec(1, 2)
    _image_axes(fig, fig.add_subplot(grid[:, 0]), image, "image (first-frame position)", "gray")
    _image_axes(fig, fig.add_subplot(grid[:, 1]), edges, "edges (Fourier-domain Sobel)", "magma")
    title = f"run {summary.get('run_id', '?')}"
    if tracking:
        ax_x = fig.add_subplot(grid[0, 2])
        ax_y = fig.add_subplot(grid[1, 2], sharex=ax_x)
        _trajectory_axes((ax_x, ax_y), t_s, traj, truth)
        rmse = summary.get("tracking_rmse_px")
        if rmse is not None:
            title += f" — tracking RMSE {rmse:.3f} px vs stage"
    title += f" — {summary.get('frames_reconstructed', len(t_s))} frames"
    fig.suptitle(title)
    return save_figure(fig, path)


def write_results(
    outdir: str | os.PathLike,
    image: np.ndarray,
    edges: np.ndarray,
    traj: Mapping[str, np.ndarray],
    t_s: np.ndarray,
    summary: Mapping,
    truth: Mapping[str, np.ndarray] | None = None,
    share: Share | None = None,
) -> dict[str, Path]:
    """Write every result file of a reconstruction into ``outdir``; returns their paths.

    ``share``: the directory and its files get its modes and group (a run's results, read by
    the service's group), every file before ``summary.json``, which is written last."""
    out = Path(outdir)
    if share is not None:
        share.mkdir(out, exist_ok=True)
    else:
        out.mkdir(parents=True, exist_ok=True)
    paths = {
        "image_npy": out / "image.npy",
        "edges_npy": out / "edges.npy",
        "trajectory_csv": out / "trajectory.csv",
        "image_png": out / "image.png",
        "edges_png": out / "edges.png",
        "trajectory_png": out / "trajectory.png",
        "panel_png": out / "panel.png",
        "summary_json": out / "summary.json",
    }
    np.save(paths["image_npy"], image)
    np.save(paths["edges_npy"], edges)
    write_trajectory_csv(paths["trajectory_csv"], traj, t_s)
    save_image_png(paths["image_png"], image, "Image (object at its first-frame position)")
    save_image_png(paths["edges_png"], edges, "Edges (Fourier-domain Sobel)", cmap="magma")
    save_trajectory_png(paths["trajectory_png"], t_s, traj, truth)
    render_panel(paths["panel_png"], image, edges, traj, t_s, summary, truth)
    if share is not None:
        for k, p in paths.items():
            if k != "summary_json":
                share.file(p)
    write_json(paths["summary_json"], {**summary, "files": {k: v.name for k, v in paths.items()}}, share)
    return paths
