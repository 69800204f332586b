"""``fsitrack config check FILE``: the refusals of loading, else what would hinder a start on
this host or looks unintended (a missing serial port, a socket group that does not exist here,
a bench wired to another PFI line, ...)."""

from __future__ import annotations

import grp
import math
import os
from pathlib import Path

from fsitrack.config.lines import key_lines
from fsitrack.config.load import ConfigError, Issue, _line_for, load_config
from fsitrack.config.models import DmdReal, ServiceConfig, StageReal

__all__ = ["check_config"]


def _writable_dir(p: Path) -> str | None:
    """Why the service could not create or write directory ``p`` (None when it can)."""
    if p.exists():
        if not p.is_dir():
            return f"{p} exists and is not a directory"
        return None if os.access(p, os.W_OK | os.X_OK) else f"{p} is not writable by this user"
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{p} does not exist and {parent} is not writable by this user, so it cannot be created"
    return None


def _photodiode_findings(cfg: ServiceConfig) -> list[tuple[tuple[str | int, ...], str]]:
    """A photodiode too slow to settle on each pattern before its sample (crosstalk)."""
    from fsitrack.drivers.daq.errors import DaqConfigError
    from fsitrack.drivers.daq.photodiode import Settling, bandwidth_for_gain, settling, time_constant

    daq = cfg.devices.daq
    pd, t = daq.photodiode, daq.timing
    if pd.gain_db is None and pd.bandwidth_hz is None:
        return []
    bw = bandwidth_for_gain(pd.gain_db if pd.gain_db is not None else 0, pd.bandwidth_hz)
    picture = 1.0 / cfg.optics.pattern_rate_hz
    if t.mode == "per_pattern":
        try:
            st = settling(picture, cfg.devices.dmd.synch_delay_us * 1e-6, bw,
                          mirror_settle_s=t.mirror_settle_s)
        except DaqConfigError:
            return []  # the timing itself is refused when the config loads
    else:  # internal: the record's first sample after the settle samples
        tau = time_constant(bw)
        wait = t.settle_samples / t.sample_rate_hz
        st = Settling(bw, tau, wait, math.exp(-wait / tau))
    if st.ok:
        return []
    key = "gain_db" if pd.bandwidth_hz is None else "bandwidth_hz"
    return [(("devices", "daq", "photodiode", key), st.message(pd.gain_db))]


def _findings(cfg: ServiceConfig) -> list[tuple[tuple[str | int, ...], str]]:
    from fsitrack.drivers.dmd.modules import MODULES as DMD_MODULES

    out: list[tuple[tuple[str | int, ...], str]] = []
    why = _writable_dir(cfg.state_dir)
    if why:
        out.append((("state_dir",), why))
    why = _writable_dir(cfg.socket.path.parent)
    if why and cfg.socket.path.parent != cfg.state_dir:
        out.append((("socket", "path"), f"socket folder: {why}"))
    if cfg.socket.group is not None:
        try:
            grp.getgrnam(cfg.socket.group)
        except KeyError:
            out.append((("socket", "group"), f"group {cfg.socket.group!r} does not exist on this host"))
    if cfg.calibration.path is not None and not cfg.calibration.path.is_file():
        out.append(
            (
                ("calibration", "path"),
                f"{cfg.calibration.path} does not exist (the service will run "
                "uncalibrated until a calibration is saved there)",
            )
        )
    dmd, daq, stage = cfg.devices.dmd, cfg.devices.daq, cfg.devices.stage
    if isinstance(dmd, DmdReal):
        lib = os.path.join(dmd.lib_dir, f"libalp{dmd.alp_version.replace('.', '')}.so")
        if dmd.alp_version == "4.2":
            out.append((("devices", "dmd", "alp_version"),
                        "ViALUX lists no Linux library for ALP-4.2 (V-7000): only Windows DLLs"))
        elif not os.path.exists(lib):
            out.append((("devices", "dmd", "lib_dir"),
                        f"{lib} does not exist: install ViALUX's ALP-{dmd.alp_version} Linux package"))
        if DMD_MODULES[dmd.module].alp_version != dmd.alp_version:
            out.append((("devices", "dmd", "alp_version"),
                        f"the {dmd.module} ships with ALP-{DMD_MODULES[dmd.module].alp_version}"))
    if isinstance(stage, StageReal) and "://" not in stage.port and not os.path.exists(stage.port):
        out.append(
            (
                ("devices", "stage", "port"),
                f"{stage.port} does not exist (stage unplugged, or see ls /dev/serial/by-id/)",
            )
        )
    out.extend(_photodiode_findings(cfg))
    rd = cfg.run_defaults
    if cfg.bench is not None:
        b = cfg.bench
        if b.wiring.sync_line != daq.sync_line:
            out.append(
                (
                    ("bench", "wiring", "sync_line"),
                    f"{b.wiring.sync_line} is not devices.daq."
                    f"sync_line {daq.sync_line}: the DAQ will see no sync edges (intended as a fault?)",
                )
            )
        if not math.isclose(b.stage_mapping.mm_per_px or 0.0, cfg.optics.mm_per_px):
            out.append(
                (
                    ("bench", "stage_mapping", "mm_per_px"),
                    f"{b.stage_mapping.mm_per_px:g} differs from "
                    f"optics.mm_per_px {cfg.optics.mm_per_px:g}: positions in mm will be off by "
                    f"{b.stage_mapping.mm_per_px / cfg.optics.mm_per_px - 1:+.1%}",
                )
            )
        size = b.scene.object_size_px
        if rd.sampling == "interval" and (2 * size > cfg.optics.M or 2 * size > cfg.optics.N):
            out.append(
                (
                    ("bench", "scene", "object_size_px"),
                    f"{size} px is not under half the "
                    f"{cfg.optics.M}x{cfg.optics.N} FOV, which interval sampling assumes",
                )
            )
        mon = rd.monitor.stage if rd.monitor is not None and rd.monitor.stage is not None else rd.stage
        at = ("run_defaults", "monitor", "stage") if mon is not rd.stage else ("run_defaults", "stage")
        if (rd.mode == "monitor" or rd.monitor is not None) and mon.kind != "none":
            d, off = b.stage_mapping.direction, b.stage_mapping.offset_px
            scale = b.stage_mapping.mm_per_px or cfg.optics.mm_per_px
            x0 = off[0] + d[0] * mon.start_mm / scale
            y0 = off[1] + d[1] * mon.start_mm / scale
            if x0 + size > 0 and x0 < cfg.optics.M and y0 + size > 0 and y0 < cfg.optics.N:
                out.append(((*at, "start_mm"),
                            f"{mon.start_mm:g} mm puts the object in view already: a monitor run sees "
                            f"no entry and fails after its arm timeout; start it out of view"))
        prog = rd.stage
        if prog.kind != "none":
            d, off = b.stage_mapping.direction, b.stage_mapping.offset_px
            scale = b.stage_mapping.mm_per_px or cfg.optics.mm_per_px
            lo, hi = sorted((prog.start_mm, prog.end_mm))
            xs = [off[0] + d[0] * p / scale for p in (lo, hi)]
            ys = [off[1] + d[1] * p / scale for p in (lo, hi)]
            if (
                max(xs) + size <= 0
                or min(xs) >= cfg.optics.M
                or max(ys) + size <= 0
                or min(ys) >= cfg.optics.N
            ):
                out.append(
                    (
                        ("run_defaults", "stage"),
                        "the object never enters the FOV along this "
                        "program (see bench.stage_mapping.offset_px)",
                    )
                )
    if rd.stage.kind != "none":
        p = rd.stage
        program_s = abs(p.end_mm - p.start_mm) / p.speed_mm_s * (p.program_kwargs() or {})["legs"]
        run_s = rd.frames * cfg.patterns_per_frame / cfg.optics.pattern_rate_hz
        if rd.mode != "monitor" and program_s < run_s:
            out.append(
                (
                    ("run_defaults", "stage", "legs"),
                    f"the motion lasts about {program_s:.2f} s, "
                    f"less than the {run_s:.2f} s of {rd.frames} frames: the last frames see a still object",
                )
            )
    if not rd.exit_leave_fov and not rd.exit_below_threshold and rd.mode == "monitor":
        out.append(
            (
                ("run_defaults", "exit_leave_fov"),
                f"a monitored run ends only after all frames or {rd.timeout_s:g} s",
            )
        )
    return out


def check_config(path: str | os.PathLike[str]) -> list[str]:
    """Human-readable findings for ``fsitrack config check FILE``; empty when all is well.

    The refusals of :func:`load_config` first (then nothing else is checked), else what
    would hinder a start on this host or looks unintended.
    """
    try:
        cfg = load_config(path)
    except FileNotFoundError:
        return [f"{path}: no such file"]
    except ConfigError as exc:
        return [i.format(exc.source) for i in exc.issues]
    lines = key_lines(Path(path).read_text(encoding="utf-8"))
    issues = [Issue(".".join(map(str, loc)), msg, _line_for(loc, lines)) for loc, msg in _findings(cfg)]
    return [i.format(str(path)) for i in sorted(issues, key=lambda i: (i.line is None, i.line or 0))]
