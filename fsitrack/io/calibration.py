"""The calibration file: a fitted stage -> FOV mapping and the dark level, as JSON.

Written by ``fsitrack calibrate`` (:mod:`fsitrack.acquire.calibrate` measures it) and read
by every later run (the stage's ground truth) and by the pictures (the scale bar in mm).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fsitrack.errors import CalibrationFileError
from fsitrack.io.atomic import Share
from fsitrack.io.results import write_json

FORMAT = "fsitrack-calibration"
VERSION = 1


@dataclass
class Calibration:
    """A fitted stage -> FOV mapping, the dark level and how they were measured."""

    px_per_mm: float
    angle_deg: float
    offset_px: tuple[float, float]
    residual_rms_px: float
    dark_v: float
    dark_noise_v: float
    positions_mm: list[float] = field(default_factory=list)
    points_px: list[list[float]] = field(default_factory=list)  # measured (x, y) per position
    residuals_px: list[float] = field(default_factory=list)  # |measured - fitted| per position
    snr: list[float] = field(default_factory=list)  # tracking amplitude / its noise per position
    geometry: dict[str, Any] = field(default_factory=dict)  # M, N, upsample, x0, y0, rate_hz
    plan: dict[str, Any] = field(default_factory=dict)  # PlanParams of the tracking plan
    config: str | None = None  # the config file the calibration ran with
    time: str = ""  # ISO 8601, UTC
    rigs: dict[str, str] = field(default_factory=dict)  # device -> "sim" | "real"
    warnings: list[str] = field(default_factory=list)

    @property
    def mm_per_px(self) -> float:
        return 1.0 / self.px_per_mm

    @property
    def direction(self) -> tuple[float, float]:
        """Unit vector of the stage axis in the FOV (x right, y down)."""
        a = math.radians(self.angle_deg)
        return (math.cos(a), math.sin(a))

    def stage_to_fov(self, mm) -> tuple[np.ndarray, np.ndarray]:
        """Stage position(s) in mm -> the object's tracked FOV position ``(x, y)`` in px."""
        mm = np.asarray(mm, dtype=np.float64)
        dx, dy = self.direction
        return (self.offset_px[0] + self.px_per_mm * dx * mm, self.offset_px[1] + self.px_per_mm * dy * mm)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["offset_px"] = list(self.offset_px)
        return {"format": FORMAT, "version": VERSION, "mm_per_px": self.mm_per_px, **d}

    @classmethod
    def from_json(cls, doc: dict[str, Any], source: str = "<calibration>") -> Calibration:
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise CalibrationFileError(f"{source}: not an fsitrack calibration (format != {FORMAT!r})")
        if doc.get("version") != VERSION:
            raise CalibrationFileError(f"{source}: version {doc.get('version')!r}, this fsitrack "
                                       f"reads version {VERSION}")
        kwargs: dict[str, Any] = {}
        for f in cls.__dataclass_fields__.values():
            if f.name in doc:
                kwargs[f.name] = doc[f.name]
        for name in ("px_per_mm", "angle_deg", "offset_px", "residual_rms_px", "dark_v", "dark_noise_v"):
            if name not in kwargs:
                raise CalibrationFileError(f"{source}: field {name!r} is missing")
        for name in ("px_per_mm", "angle_deg", "residual_rms_px", "dark_v", "dark_noise_v"):
            v = kwargs[name]
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise CalibrationFileError(f"{source}: field {name!r} must be a finite number, got {v!r}")
            kwargs[name] = float(v)
        if kwargs["px_per_mm"] <= 0:
            raise CalibrationFileError(f"{source}: field 'px_per_mm' must be > 0")
        off = kwargs["offset_px"]
        if (not isinstance(off, list | tuple) or len(off) != 2
                or not all(isinstance(v, int | float) and math.isfinite(v) for v in off)):
            raise CalibrationFileError(f"{source}: field 'offset_px' must be [x, y], got {off!r}")
        kwargs["offset_px"] = (float(off[0]), float(off[1]))
        return cls(**kwargs)


def calibration_path(cfg) -> Path:
    """Where a config keeps its calibration: ``calibration.path``, else ``<state_dir>/calibration.json``."""
    if cfg.calibration.path is not None:
        return Path(cfg.calibration.path)
    return Path(cfg.state_dir).expanduser() / "calibration.json"


def save_calibration(cal: Calibration, path, share: Share | None = None) -> Path:
    """Write atomically (a reader never sees half a file); ``share``: its mode and group."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_json(path, cal.to_json(), share)


def load_calibration(path) -> Calibration:
    """Read a calibration written by :func:`save_calibration`.

    Raises
    ------
    CalibrationFileError
        No file, not JSON, or a field missing or wrong (the message names file and field).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(f"{path}: no calibration file (run `fsitrack calibrate`)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationFileError(f"{path}: cannot read ({e})") from e
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise CalibrationFileError(f"{path}: not JSON ({e})") from e
    return Calibration.from_json(doc, str(path))


def image_scale(config: dict | None) -> dict:
    """The image scale a run's pictures and its jump test use, from its config (the manifest's
    ``config`` snapshot, a dict): ``{"mm_per_px", "source"}``.

    The stored calibration's (``calibration.path``, else ``<state_dir>/calibration.json``) when
    it can be read; on the simulated bench, its own optics (``bench.stage_mapping.mm_per_px``:
    the truth of a simulation); else ``optics.mm_per_px``, the value the optics were designed for
    (``source`` says "nominal"); ``mm_per_px`` None when the config names none.
    """
    config = config or {}
    cal_path = (config.get("calibration") or {}).get("path")
    state_dir = config.get("state_dir")
    path = Path(cal_path) if cal_path else None
    if path is None and state_dir:
        path = Path(state_dir).expanduser() / "calibration.json"
    if path is not None and path.exists():
        try:
            return {"mm_per_px": float(load_calibration(path).mm_per_px), "source": f"calibration {path}"}
        except CalibrationFileError:
            pass  # a damaged file: the nominal scale, and the source says so
    kinds = {(d or {}).get("kind") for d in (config.get("devices") or {}).values()}
    bench = ((config.get("bench") or {}).get("stage_mapping") or {}).get("mm_per_px")
    if kinds == {"sim"} and bench:
        return {"mm_per_px": float(bench), "source": "the simulated bench's optics"}
    nominal = (config.get("optics") or {}).get("mm_per_px")
    if nominal:
        return {"mm_per_px": float(nominal), "source": "nominal (optics.mm_per_px; not calibrated)"}
    return {"mm_per_px": None, "source": "no scale: no calibration and no optics.mm_per_px"}


def calibration_record(path) -> dict:
    """What a run's manifest records of the calibration it ran with (``calibration``): the file,
    its SHA-256 and the values used (scale, angle, offset, dark level, when it was measured), or
    ``present`` False and ``why``."""
    import hashlib

    path = Path(path)
    doc: dict[str, Any] = {"path": str(path), "present": False}
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return {**doc, "why": f"no calibration file {path.name} (`fsitrack calibrate` writes it)"}
    except OSError as e:
        return {**doc, "why": f"cannot read {path}: {e.strerror or e}"}
    doc.update(present=True, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    try:
        cal = Calibration.from_json(json.loads(data), str(path))
    except (CalibrationFileError, ValueError, UnicodeDecodeError) as e:
        return {**doc, "valid": False, "why": str(e)}
    doc.update(valid=True, time=cal.time, px_per_mm=cal.px_per_mm, mm_per_px=cal.mm_per_px,
               angle_deg=cal.angle_deg, offset_px=list(cal.offset_px), residual_rms_px=cal.residual_rms_px,
               dark_v=cal.dark_v, dark_noise_v=cal.dark_noise_v, config=cal.config, rigs=dict(cal.rigs))
    return doc
