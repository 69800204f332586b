"""``fsitrack calibrate``: measure and store the stage -> FOV mapping and the dark level.

The daemon holds the devices, so the measurement runs inside it (RPC ``calibrate``), and the
daemon stores the result where its config says; ``--local`` opens the rig from this process,
only when no daemon answers (a real DMD, DAQ or serial port admits one owner)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fsitrack.cli.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from fsitrack.errors import CalibrationError


def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` to an ``argparse`` sub-parser set; its ``func`` is :func:`cmd_calibrate`."""
    sp = subparsers.add_parser(
        "calibrate", help="fit stage mm -> FOV px and measure the dark level; store it for later runs")
    sp.add_argument("--config", type=Path, default=None,
                    help="service config (default: the embedded simulated bench, configs/sim.toml)")
    sp.add_argument("--socket", type=Path, default=None, help="control socket (default: from config)")
    sp.add_argument("--local", action="store_true",
                    help="open the rig here instead of asking the daemon (only when no daemon runs)")
    sp.add_argument("--range", dest="range_mm", default=None, metavar="A:B",
                    help="stage span in mm that keeps the object in view (default: the stage program's)")
    sp.add_argument("--positions", type=int, default=8, help="stage positions (default 8)")
    sp.add_argument("--frames", type=int, default=4, help="tracking frames per position (default 4)")
    sp.add_argument("--dark-patterns", type=int, default=2000, help="samples for the dark level")
    sp.add_argument("--min-snr", type=float, default=5.0,
                    help="tracking signal / noise under which the object counts as out of view")
    sp.add_argument("--out", type=Path, default=None,
                    help="also write a copy here (--local: where to write; default: calibration.path, "
                         "else <state_dir>/calibration.json)")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_calibrate)
    return sp


def _parse_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    parts = str(text).split(":")
    if len(parts) != 2:
        raise ValueError(f"--range {text!r}: use A:B in mm, e.g. 30:60")
    try:
        return (float(parts[0]), float(parts[1]))
    except ValueError:
        raise ValueError(f"--range {text!r}: A and B must be numbers (mm)") from None


def _daemon_answers(args) -> bool:
    from fsitrack.cli.common import client
    from fsitrack.errors import DaemonNotRunning

    try:
        with client(args, timeout=5.0) as c:
            c.call("status")
        return True
    except (DaemonNotRunning, OSError):
        return False


def cmd_calibrate(args) -> int:
    """``fsitrack calibrate``: 0 stored, 1 the measurement failed, 2 bad usage or config, 3 no
    daemon (and no ``--local``)."""
    if not getattr(args, "local", False):
        return _calibrate_in_daemon(args)
    if _daemon_answers(args):
        print("calibrate: a daemon answers and holds the devices: drop --local (it calibrates "
              "on its own rig)", file=sys.stderr)
        return EXIT_USAGE
    return _calibrate_here(args)


def _calibrate_in_daemon(args) -> int:
    from fsitrack.cli.common import EXIT_NO_DAEMON, client, socket_path
    from fsitrack.errors import DaemonNotRunning
    from fsitrack.io.calibration import Calibration, save_calibration

    try:
        range_mm = _parse_range(getattr(args, "range_mm", None))
    except ValueError as e:
        print(f"calibrate: {e}", file=sys.stderr)
        return EXIT_USAGE
    params = {"positions": int(getattr(args, "positions", 8)), "frames": int(getattr(args, "frames", 4)),
              "dark_patterns": int(getattr(args, "dark_patterns", 2000)),
              "min_snr": float(getattr(args, "min_snr", 5.0))}
    if range_mm is not None:
        params["range_mm"] = list(range_mm)
    try:
        with client(args, timeout=None) as c:
            print(f"calibrate: measuring on the daemon's rig ({socket_path(args)}) ...", file=sys.stderr)
            doc = c.call("calibrate", **params)
    except DaemonNotRunning as e:
        print(f"calibrate: {e}; start the daemon, or measure here with `fsitrack calibrate --local` "
              "(only while no daemon holds the devices)", file=sys.stderr)
        return EXIT_NO_DAEMON
    cal = Calibration.from_json(doc, "the daemon's answer")
    path = doc["path"]
    if getattr(args, "out", None) is not None:
        save_calibration(cal, args.out)
    return _report(args, cal, path, also=getattr(args, "out", None))


def _calibrate_here(args) -> int:
    from tqdm import tqdm

    from fsitrack.acquire.calibrate import calibrate
    from fsitrack.config import ConfigError, default_config_path, load_config
    from fsitrack.drivers.errors import DeviceError
    from fsitrack.io.calibration import calibration_path, save_calibration

    config_path = getattr(args, "config", None) or default_config_path()
    try:
        cfg = load_config(config_path)
        range_mm = _parse_range(getattr(args, "range_mm", None))
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"calibrate: {e}", file=sys.stderr)
        return EXIT_USAGE
    positions = int(getattr(args, "positions", 8))
    bar = tqdm(total=positions + 1, desc="calibrate", unit="step", file=sys.stderr)

    def step(what: str) -> None:
        bar.update(1)
        bar.set_postfix_str(what)

    try:
        cal = calibrate(cfg, range_mm=range_mm, positions=positions, frames=int(getattr(args, "frames", 4)),
                        dark_patterns=int(getattr(args, "dark_patterns", 2000)),
                        min_snr=float(getattr(args, "min_snr", 5.0)),
                        config_name=str(config_path), progress=step)
    except ValueError as e:
        bar.close()
        print(f"calibrate: {e}", file=sys.stderr)
        return EXIT_USAGE
    except CalibrationError as e:
        bar.close()
        print(f"calibrate: {e}", file=sys.stderr)
        return EXIT_FAILED
    except DeviceError as e:
        bar.close()
        print(f"calibrate: {e.device}: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_FAILED
    bar.close()
    out = getattr(args, "out", None) or calibration_path(cfg)
    try:
        path = save_calibration(cal, out)
    except OSError as e:
        print(f"calibrate: cannot write {out}: {e}", file=sys.stderr)
        return EXIT_FAILED
    return _report(args, cal, path)


def _report(args, cal, path, also=None) -> int:
    for w in cal.warnings:
        print(f"calibrate: warning: {w}", file=sys.stderr)
    if getattr(args, "json", False):
        print(json.dumps({**cal.to_json(), "path": str(path), **({"copy": str(also)} if also else {})},
                         sort_keys=True))
    else:
        print(f"{cal.mm_per_px:.5f} mm/px ({cal.px_per_mm:.4f} px/mm), angle {cal.angle_deg:.3f} deg, "
              f"offset ({cal.offset_px[0]:.2f}, {cal.offset_px[1]:.2f}) px, residual RMS "
              f"{cal.residual_rms_px:.3f} px; dark {cal.dark_v:.6g} V (noise {cal.dark_noise_v:.3g} V)")
        print(f"stored in {path}" + (f" (a copy in {also})" if also else ""))
    return EXIT_OK
