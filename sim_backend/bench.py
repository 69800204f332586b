"""The simulated optical bench shared by the DMD, DAQ and stage fakes.

:class:`Bench` implements :class:`~fsitrack.sim.wiring.BenchPort`: one clock
(:mod:`.bench_clock`), one scene (a background and an object whose FOV
position follows the stage), the optics that map FOV pixels to ``u x u``
mirrors of the DMD window, the photodiode (the forward model of
:mod:`fsitrack.sim.forward` plus read and shot noise) and the wiring (which
DAQ terminal the DMD's sync out reaches).  :class:`SimRig` wires the three
fakes to a bench and hands back the real drivers on them.

The model and its assumptions are documented in ``docs/drivers/bench.md``.

::

    bench = Bench.from_config({"optics": {"M": 32, "N": 32, "upsample": 2}})
    with SimRig(bench) as rig:
        rig.dmd.allocate(...); rig.dmd.upload(...)
        acq = rig.daq.acquire_per_pattern(20_000, n_patterns=L)
        rig.dmd.start()
        for block in acq.blocks(): ...
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import threading
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from . import forward
from .bench_clock import FastClock, RealTimeClock, make_clock
from .scenes import make_scene
from .wiring import DisplaySchedule

__all__ = [
    "Bench",
    "BenchConfig",
    "BenchFaults",
    "OpticsConfig",
    "PhotodiodeConfig",
    "SimRig",
    "StageMapping",
    "WiringConfig",
]

ROW_BYTES = 128
DMD_ROWS, DMD_COLS = 768, 1024
_EPS = 1e-6  # fraction of a picture time: edge times sit on pattern starts when delay is 0


# ================================================================ configuration


class BenchConfigError(ValueError):
    """A bench setting is wrong; ``field`` names it (dotted path)."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"bench config {field_name}: {message}")
        self.field = field_name


@dataclass(frozen=True)
class OpticsConfig:
    """The DMD window imaged onto the scene: FOV pixel (i, j) = mirrors
    ``dmd_y0 + i*u .. +u``, ``dmd_x0 + j*u .. +u`` (the names of the service config's ``[optics]``)."""

    M: int = 128  # FOV width (pixels)
    N: int = 128  # FOV height
    upsample: int = 2  # mirrors per FOV pixel side
    dmd_x0: int = 256  # mirror column of the window's left edge
    dmd_y0: int = 256  # mirror row of the window's top edge

    def __post_init__(self) -> None:
        for name in ("M", "N", "upsample"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise BenchConfigError(f"optics.{name}", f"must be a positive integer, got {v!r}")
        if self.dmd_x0 < 0 or self.dmd_x0 + self.M * self.upsample > DMD_COLS:
            raise BenchConfigError("optics.dmd_x0", f"window columns {self.dmd_x0}.. do not fit 1024")
        if self.dmd_y0 < 0 or self.dmd_y0 + self.N * self.upsample > DMD_ROWS:
            raise BenchConfigError("optics.dmd_y0", f"window rows {self.dmd_y0}.. do not fit 768")
        if (self.M * self.upsample) % 8:
            raise BenchConfigError("optics.M", "M * upsample mirrors must be a multiple of 8")


@dataclass(frozen=True)
class StageMapping:
    """Where the object is in the FOV for a stage position.

    Object top-left (FOV px) = ``offset_px + direction * position_mm / mm_per_px``
    with ``direction`` normalised to a unit vector (x right, y down).
    """

    direction: tuple[float, float] = (1.0, 0.0)
    mm_per_px: float = 0.435  # paper: 0.435 mm per FOV pixel at the object plane
    offset_px: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=float)
        if d.shape != (2,) or not np.all(np.isfinite(d)) or np.hypot(*d) == 0:
            raise BenchConfigError("stage_mapping.direction", f"must be a non-zero 2-vector, got {d!r}")
        object.__setattr__(self, "direction", tuple(float(v) for v in d / np.hypot(*d)))
        if not (math.isfinite(self.mm_per_px) and self.mm_per_px > 0):
            raise BenchConfigError("stage_mapping.mm_per_px", f"must be > 0, got {self.mm_per_px!r}")
        o = tuple(float(v) for v in self.offset_px)
        if len(o) != 2:
            raise BenchConfigError("stage_mapping.offset_px", "must be (x, y)")
        object.__setattr__(self, "offset_px", o)

    def fov_px(self, position_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Object top-left ``(x, y)`` in FOV pixels for stage positions in mm."""
        p = np.asarray(position_mm, dtype=float) / self.mm_per_px
        return self.offset_px[0] + self.direction[0] * p, self.offset_px[1] + self.direction[1] * p


@dataclass(frozen=True)
class PhotodiodeConfig:
    """``volts = dark_v + alpha_v * (pattern . scene)`` plus noise (see forward.buckets_binary).

    ``read_noise_v``: Gaussian sigma (V) on every sample.  ``shot_noise_v``: shot
    noise sigma (V) at 1 V of signal above dark; it scales with the square root
    of the signal.  ``seed`` seeds the noise generator.

    Dynamics (off by default: the ideal detector of the forward model):
    ``gain_db`` (a PDA100A2 gain setting) makes the photodiode a single-pole
    low-pass with the bandwidth of that gain (``bandwidth_hz`` overrides the
    table, :mod:`fsitrack.drivers.daq.photodiode`); ``mirror_switch_s`` is how long
    the mirrors take to go from one picture to the next after the picture starts:
    in that time the light blends linearly from the old picture to the new one.
    """

    channel: str = "Dev1/ai0"
    alpha_v: float = 1e-3  # V per unit of (superpixel fraction x radiance)
    dark_v: float = 0.01  # V with no light (also the value while the DMD is parked)
    read_noise_v: float = 0.0
    shot_noise_v: float = 0.0
    seed: int = 0
    gain_db: int | None = None
    bandwidth_hz: float | None = None
    mirror_switch_s: float = 0.0

    def __post_init__(self) -> None:
        if self.gain_db is not None or self.bandwidth_hz is not None:
            from fsitrack.drivers.daq.errors import DaqConfigError
            from fsitrack.drivers.daq.photodiode import bandwidth_for_gain

            try:
                bandwidth_for_gain(self.gain_db if self.gain_db is not None else 0,
                                   self.bandwidth_hz)
            except DaqConfigError as exc:
                raise BenchConfigError(exc.field, str(exc).split(": ", 1)[-1]) from None
        if not (math.isfinite(self.mirror_switch_s) and self.mirror_switch_s >= 0):
            raise BenchConfigError("photodiode.mirror_switch_s",
                                   f"must be >= 0, got {self.mirror_switch_s!r}")

    @property
    def tau_s(self) -> float:
        """Time constant of the low-pass (0: no low-pass)."""
        if self.gain_db is None and self.bandwidth_hz is None:
            return 0.0
        from fsitrack.drivers.daq.photodiode import bandwidth_for_gain, time_constant

        gain = self.gain_db if self.gain_db is not None else 0
        return time_constant(bandwidth_for_gain(gain, self.bandwidth_hz))


@dataclass(frozen=True)
class WiringConfig:
    """Which DAQ terminal the DMD's sync out reaches (and what drives trigger-in)."""

    sync_line: str = "/Dev1/PFI0"
    #: a DAQ terminal name documenting what drives the DMD's trigger-in; the bench
    #: pulses it with :meth:`Bench.trigger_in` (the DAQ fake has no outputs).
    trigger_in_line: str | None = None


@dataclass(frozen=True)
class BenchConfig:
    """Everything a bench is built from (``Bench.from_config`` takes this or a mapping)."""

    clock: str = "fast"  # "fast" or "realtime"
    optics: OpticsConfig = field(default_factory=OpticsConfig)
    stage_mapping: StageMapping = field(default_factory=StageMapping)
    photodiode: PhotodiodeConfig = field(default_factory=PhotodiodeConfig)
    wiring: WiringConfig = field(default_factory=WiringConfig)
    #: keyword arguments of :func:`fsitrack.sim.scenes.make_scene` (used when no
    #: ``Scene`` is passed to the bench)
    scene: dict[str, Any] = field(default_factory=dict)
    #: dtype of the per-slot superpixel counts cache: ``"uint8"`` (1 byte per FOV
    #: pixel per slot: 131 MB for 8,000 slots at 128 x 128); ``"float64"`` is 8x the
    #: memory and no faster (the background term is cached per slot either way).
    counts_dtype: str = "uint8"

    def __post_init__(self) -> None:
        if self.clock not in ("fast", "realtime"):
            raise BenchConfigError("clock", f"must be 'fast' or 'realtime', got {self.clock!r}")
        if self.counts_dtype not in ("float64", "uint8"):
            raise BenchConfigError("counts_dtype", "must be 'float64' or 'uint8'")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BenchConfig:
        """Build from a mapping such as a parsed ``[bench]`` TOML table; unknown keys
        are refused by name."""
        sections = {"optics": OpticsConfig, "stage_mapping": StageMapping,
                    "photodiode": PhotodiodeConfig, "wiring": WiringConfig}
        _refuse_unknown("", data, {f.name for f in fields(cls)})
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key in sections:
                if isinstance(value, sections[key]):
                    kwargs[key] = value
                    continue
                if not isinstance(value, dict):
                    raise BenchConfigError(key, "must be a table")
                _refuse_unknown(f"{key}.", value, {f.name for f in fields(sections[key])})
                kwargs[key] = sections[key](**{k: _tuple(v) for k, v in value.items()})
            else:
                kwargs[key] = value
        return cls(**kwargs)


def _tuple(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def _refuse_unknown(prefix: str, data: dict, known: set[str]) -> None:
    if not isinstance(data, dict):
        raise BenchConfigError(prefix.rstrip(".") or "bench", "must be a table")
    for key in data:
        if key not in known:
            raise BenchConfigError(
                f"{prefix}{key}", f"unknown setting (known: {', '.join(sorted(known))})")


# ================================================================ the bench


@dataclass
class _Run:
    schedule: DisplaySchedule
    end: float  # bench time after which nothing is shown (inf while looping)

    @property
    def total(self) -> int | None:
        s = self.schedule
        return None if s.repeats == 0 else s.repeats * len(s.playlist)


class Bench:
    """The simulated bench: clock, scene, optics, photodiode and wiring.

    Parameters
    ----------
    config : BenchConfig, optional
    scene : forward.Scene, optional
        Background ``(N, M)`` and object; default built from ``config.scene``.
    clock : optional
        Any object with ``now()``/``sleep()``; default from ``config.clock``.
    """

    def __init__(
        self,
        config: BenchConfig | None = None,
        *,
        scene: forward.Scene | None = None,
        clock: Any = None,
    ) -> None:
        self.config = config or BenchConfig()
        opt = self.config.optics
        self.clock = clock if clock is not None else make_clock(self.config.clock)
        self.scene = scene if scene is not None else make_scene(opt.M, opt.N, **self.config.scene)
        if self.scene.shape != (opt.N, opt.M):
            raise BenchConfigError(
                "scene", f"background is {self.scene.shape}, the FOV is N x M = {(opt.N, opt.M)}")
        self.optics = opt
        self.mapping = self.config.stage_mapping
        self.photodiode = self.config.photodiode
        self.wiring = self.config.wiring
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(self.photodiode.seed)
        # pattern memory, window only: slot -> packed rows (N*u, nbytes) covering the window
        u = opt.upsample
        self._byte0 = opt.dmd_x0 // 8
        self._nbytes = (opt.dmd_x0 + opt.M * u + 7) // 8 - self._byte0
        # content-addressed: a slot names a content id (cid); equal windows share one cid, so a
        # plan uploaded in display order (20,000 slots of ~8,000 patterns) converts each once
        self._slot_cid = np.full(0, -1, dtype=np.int64)
        self._cid_of: dict[bytes, int] = {}  # blake2b of the window -> cid
        self._window: dict[int, np.ndarray] = {}  # cid -> window rows (N*u, nbytes)
        self._pending: set[int] = set()  # cids to convert
        self._counts = np.zeros((0, opt.N, opt.M), dtype=self.config.counts_dtype)
        self._valid = np.zeros(0, dtype=bool)
        # background term sum(counts[s] * B) per slot, valid for the background in _bg_ref
        self._bgdot = np.zeros(0)
        self._bg_ref: np.ndarray | None = None
        # display, stage, faults
        self._runs: list[_Run] = []
        self._dmd_dead_from = math.inf
        self._traj_t = np.zeros(0)
        self._traj_p = np.zeros(0)
        self.faults = BenchFaults(self)
        self.dmd_fakes: list[Any] = []
        self.stats = {"volts_calls": 0, "samples": 0, "forward_calls": 0}

    @classmethod
    def from_config(
        cls, config: BenchConfig | dict[str, Any] | None = None, *,
        scene: forward.Scene | None = None, clock: Any = None,
    ) -> Bench:
        if config is None or isinstance(config, BenchConfig):
            return cls(config, scene=scene, clock=clock)
        return cls(BenchConfig.from_dict(config), scene=scene, clock=clock)

    # ------------------------------------------------------------ DMD side
    def dmd_memory_written(self, slot: int, packed_rows: np.ndarray, row0: int) -> None:
        opt = self.optics
        rows = np.asarray(packed_rows, dtype=np.uint8)
        h = opt.N * opt.upsample
        lo, hi = max(row0, opt.dmd_y0), min(row0 + rows.shape[0], opt.dmd_y0 + h)
        slot = int(slot)
        with self._lock:
            old = int(self._slot_cid[slot]) if slot < self._slot_cid.size else -1
            cols = slice(self._byte0, self._byte0 + self._nbytes)
            if lo == opt.dmd_y0 and hi == opt.dmd_y0 + h:
                win = np.ascontiguousarray(rows[lo - row0 : hi - row0, cols])
            else:
                win = (self._window[old].copy() if old >= 0
                       else np.zeros((h, self._nbytes), dtype=np.uint8))
                if lo < hi:
                    win[lo - opt.dmd_y0 : hi - opt.dmd_y0] = rows[lo - row0 : hi - row0, cols]
            key = hashlib.blake2b(win, digest_size=16).digest()
            cid = self._cid_of.get(key)
            if cid is None:
                cid = self._cid_of[key] = len(self._cid_of)
                self._window[cid] = np.array(win)
                self._pending.add(cid)
            if slot >= self._slot_cid.size:
                grown = np.full(max(slot + 1, 2 * self._slot_cid.size, 64), -1, dtype=np.int64)
                grown[: self._slot_cid.size] = self._slot_cid
                self._slot_cid = grown
            self._slot_cid[slot] = cid
            if len(self._pending) >= 64:
                self._convert()

    def dmd_started(self, schedule: DisplaySchedule) -> None:
        with self._lock:
            self._convert()
            for run in self._runs:
                run.end = min(run.end, schedule.t0)
            total = schedule.repeats * len(schedule.playlist)
            end = schedule.t0 + total * schedule.picture_time_s if schedule.repeats else math.inf
            self._runs.append(_Run(schedule, min(end, self._dmd_dead_from)))

    def dmd_stopped(self, t: float) -> None:
        with self._lock:
            for run in self._runs:
                run.end = min(run.end, t)

    def prepare(self) -> None:
        """Convert every uploaded pattern to superpixel counts now (else done lazily)."""
        with self._lock:
            self._convert()

    @property
    def cache_bytes(self) -> int:
        """Bytes the bench holds for the uploaded slots (the ALP fake keeps no picture data)."""
        with self._lock:
            n = self._counts.nbytes + self._bgdot.nbytes + self._valid.nbytes + self._slot_cid.nbytes
            n += sum(w.nbytes for w in self._window.values())
        return n

    def full_entry_volts(self) -> float:
        """The background-subtracted photodiode signal with every mirror of the window on, once the
        object is wholly in view: what a physicist reads once with the object placed in the FOV,
        and the scale a threshold "fraction of full entry" refers to."""
        sc = self.scene
        h, w = sc.obj.shape
        return self.photodiode.alpha_v * float(sc.obj.sum() - (sc.background[:h, :w] * sc.mask).sum())

    def view_mm(self) -> float:
        """The stage position (mm) that puts the object in the middle of the FOV, wholly in view
        when it is smaller than the FOV: where ``fsitrack level`` measures the full entry."""
        h, w = self.scene.obj.shape
        m = self.mapping
        target = np.array([(self.optics.M - w) / 2.0, (self.optics.N - h) / 2.0])
        along = float(np.dot(target - np.asarray(m.offset_px), np.asarray(m.direction)))
        return along * m.mm_per_px

    def scene_truth(self, x0: float, y0: float, origin: tuple[int, int],
                    shape: tuple[int, int]) -> np.ndarray:
        """The background-subtracted scene with the object's top-left at ``(x0, y0)`` px, cut to an
        image window at ``origin`` (x, y) of ``shape`` (rows, columns), wrapping like the FFT."""
        full = self.scene.render(x0, y0) - self.scene.background
        N, M = full.shape
        r = (origin[1] + np.arange(shape[0])) % N
        c = (origin[0] + np.arange(shape[1])) % M
        return full[np.ix_(r, c)]

    def release(self) -> None:
        """Drop what the bench and its DMD fakes hold per uploaded slot, once the rig is closed.

        A bench, its fakes and their drivers refer to each other (cycles), so a finished run's
        bench is freed by the cyclic garbage collector, whenever that runs: meanwhile the next
        runs' benches pile up (at 128 x 128 one holds ~1.1 GB: counts, window rows and the DMD's
        pattern memory; the soak's daemon sat at 2 GB).  The rest of the bench stays usable for
        inspection; showing a slot again needs a new upload.
        """
        opt = self.optics
        with self._lock:
            self._window.clear()
            self._pending.clear()
            self._cid_of.clear()
            self._slot_cid = np.full(0, -1, dtype=np.int64)
            self._counts = np.zeros((0, opt.N, opt.M), dtype=self.config.counts_dtype)
            self._valid = np.zeros(0, dtype=bool)
            self._bgdot = np.zeros(0)
            self._bg_ref = None

    @property
    def schedules(self) -> list[DisplaySchedule]:
        """Every display run the DMD started, oldest first."""
        with self._lock:
            return [r.schedule for r in self._runs]

    def trigger_in(self, t: float | None = None) -> bool:
        """A rising edge on the DMD's trigger-in (external trigger mode); True if a run started."""
        return any([fake.trigger_in(t) for fake in self.dmd_fakes])

    def attach_dmd(self, fake: Any) -> None:
        """Let the bench reach a DMD fake (trigger-in, timed unplug)."""
        self.dmd_fakes.append(fake)
        self.faults.dmd = fake

    # ------------------------------------------------------------ stage side
    def stage_moved(self, times: np.ndarray, positions_mm: np.ndarray) -> None:
        """A report supersedes everything earlier reports said from its first time on."""
        t = np.asarray(times, dtype=float).ravel()
        p = np.asarray(positions_mm, dtype=float).ravel()
        if t.shape != p.shape or t.size == 0:
            raise ValueError("stage_moved needs matching, non-empty times and positions")
        with self._lock:
            keep = self._traj_t < t[0]
            self._traj_t = np.concatenate([self._traj_t[keep], t])
            self._traj_p = np.concatenate([self._traj_p[keep], p])

    def forget_stage_before(self, t: float) -> None:
        """Drop stage reports older than ``t`` (a long run with a polled real stage)."""
        with self._lock:
            keep = self._traj_t >= t
            if not keep.all() and keep.sum() >= 1:
                self._traj_t, self._traj_p = self._traj_t[keep], self._traj_p[keep]

    def stage_position_mm(self, times: np.ndarray) -> np.ndarray:
        """Stage position at bench times (piecewise linear; constant outside the reports)."""
        with self._lock:
            tt, pp = self._traj_t, self._traj_p
        if tt.size == 0:
            return np.zeros(np.shape(times))
        return np.interp(np.asarray(times, dtype=float), tt, pp)

    def object_position(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Object top-left ``(x, y)`` in FOV px at bench times."""
        return self.mapping.fov_px(self.stage_position_mm(times))

    # ------------------------------------------------------------ DAQ side
    def sync_edges(self, line: str, t0: float, t1: float) -> np.ndarray:
        if t1 <= t0 or line.lower() != self.wiring.sync_line.lower():
            return np.empty(0)
        with self._lock:
            runs = [(r.schedule, r.end, r.total) for r in self._runs]
        out = []
        for s, end, total in runs:
            pt, first = s.picture_time_s, s.t0 + s.sync_delay_s
            a = max(0, math.floor((t0 - first) / pt) - 1)
            b = math.ceil((min(t1, end) - first) / pt) + 1
            if total is not None:
                b = min(b, total)
            if b <= a:
                continue
            e = first + np.arange(a, b) * pt
            out.append(e[(e >= t0) & (e < t1) & (e < end)])
        return np.concatenate(out) if out else np.empty(0)

    def displayed(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For bench times: ``(slot, pattern_index, mid_time)``; slot -1 where nothing is shown.

        ``pattern_index`` counts from the start of the run showing at that time.
        """
        slot, index, mid, _ = self._displayed(times)
        return slot, index, mid

    def _displayed(self, times: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`displayed` plus each time's picture time (nan where nothing is shown)."""
        t = np.asarray(times, dtype=float)
        slot = np.full(t.shape, -1, dtype=np.int64)
        index = np.full(t.shape, -1, dtype=np.int64)
        mid = np.full(t.shape, np.nan)
        period = np.full(t.shape, np.nan)
        with self._lock:
            runs = [(r.schedule, r.end) for r in self._runs]
        for s, end in runs:
            inside = (t >= s.t0) & (t < end)
            if not inside.any():
                continue
            pt = s.picture_time_s
            n = np.floor((t[inside] - s.t0) / pt + _EPS).astype(np.int64)
            if s.slots is not None:  # a FLUT rewritten while it plays
                slot[inside] = s.slots(n)
            else:
                pl = np.asarray(s.playlist, dtype=np.int64)
                slot[inside] = pl[n % len(pl)]
            index[inside] = n
            mid[inside] = s.t0 + (n + 0.5) * pt
            period[inside] = pt
        return slot, index, mid, period

    def _light(self, t: np.ndarray) -> np.ndarray:
        """Noiseless photodiode level of the picture shown at each time (dark where none)."""
        slot, _, mid, _ = self._displayed(t)
        v = np.full(t.shape, float(self.photodiode.dark_v))
        on = slot >= 0
        if on.any():
            x, y = self.object_position(mid[on])
            v[on] = self._volts(slot[on], x, y)
        return v

    def _dynamic_light(self, t: np.ndarray) -> np.ndarray:
        """Photodiode output with mirror switching and the single-pole low-pass.

        Picture ``n`` starts at ``s_n``; its light replaces picture ``n-1``'s linearly
        over ``mirror_switch_s``.  The low-pass sees each transition as a step at its
        middle ``e_n = s_n + w/2`` (exact for ``w = 0``; for ``w > 0`` the error is of
        order ``w / tau`` of the step and only during the transition) and responds
        ``y(t) = L_K + sum_j (L_j - L_{j+1}) (1 - exp(-(t - e_j)/tau))`` over the
        ``K`` latest steps at or before ``t``, the detector settled on ``L_K`` before
        them.  Without a low-pass the output is the blend itself.
        """
        pd = self.photodiode
        tau, w = pd.tau_s, pd.mirror_switch_s
        slot, _, mid, period = self._displayed(t)
        on = slot >= 0
        pt = np.where(on, period, 0.0)
        start = np.where(on, mid - pt / 2, t)
        if tau == 0.0:
            now, before = self._light(t), self._light(np.where(on, start - pt / 2, t))
            f = np.clip((t - start) / w, 0.0, 1.0) if w > 0 else np.ones(t.shape)
            return np.where(on, before + (now - before) * f, now)
        finite = pt[on] if on.any() else np.array([1.0])
        k = int(min(64, max(2, math.ceil(16.0 * tau / float(np.min(finite))) + 1)))
        # picture j back (j = 0 current) and the step into it; for t inside the current
        # transition's first half the latest step is the previous picture's
        j = np.arange(k + 1)
        mids = mid[:, None] - j[None, :] * pt[:, None]
        levels = self._light(np.where(on[:, None], mids, t[:, None]).ravel()).reshape(mids.shape)
        steps = start[:, None] - j[None, :] * pt[:, None] + w / 2
        since = t[:, None] - steps[:, :k]
        gain = np.where(since >= 0, 1.0 - np.exp(-np.maximum(since, 0.0) / tau), 0.0)
        y = levels[:, k] + np.sum((levels[:, :k] - levels[:, 1:]) * gain, axis=1)
        return np.where(on, y, self._light(t))

    def photodiode_volts(self, channel: str, times: np.ndarray) -> np.ndarray:
        t = np.asarray(times, dtype=float)
        if channel != self.photodiode.channel:
            return np.zeros(t.shape)
        pd = self.photodiode
        if pd.tau_s > 0 or pd.mirror_switch_s > 0:
            v = self._dynamic_light(t)
        else:
            v = self._light(t)
        with self._lock:
            self.stats["volts_calls"] += 1
            self.stats["samples"] += int(t.size)
            if pd.read_noise_v > 0:
                v = v + self._rng.normal(0.0, pd.read_noise_v, size=t.shape)
            if pd.shot_noise_v > 0:
                sig = np.maximum(v - pd.dark_v, 0.0)
                v = v + self._rng.normal(0.0, 1.0, size=t.shape) * pd.shot_noise_v * np.sqrt(sig)
        return v

    def bucket_volts(self, slots: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Noiseless photodiode volts for slots shown with the object at ``(x, y)``."""
        return self._volts(np.asarray(slots, dtype=np.int64), np.asarray(x, float),
                           np.asarray(y, float))

    # ------------------------------------------------------------ internals
    def _convert(self) -> None:
        """Superpixel counts of the pending content ids (under the lock; arrays indexed by cid)."""
        if not self._pending:
            return
        opt = self.optics
        u = opt.upsample
        slots = np.array(sorted(self._pending), dtype=np.int64)
        self._pending.clear()
        top = int(slots[-1]) + 1
        if top > len(self._valid):
            cap = max(top, 2 * len(self._valid), 64)
            counts = np.zeros((cap, opt.N, opt.M), dtype=self._counts.dtype)
            counts[: len(self._counts)] = self._counts
            valid = np.zeros(cap, dtype=bool)
            valid[: len(self._valid)] = self._valid
            bgdot = np.zeros(cap)
            bgdot[: len(self._bgdot)] = self._bgdot
            self._counts, self._valid, self._bgdot = counts, valid, bgdot
        packed = np.stack([self._window[int(s)] for s in slots])
        shift = opt.dmd_x0 - 8 * self._byte0
        width = opt.M * u
        if shift == 0:
            window = packed[:, :, : width // 8]
        else:  # window not on a byte boundary: take mirror columns dmd_x0.. and re-pack
            bits = np.unpackbits(packed, axis=-1, bitorder="big")[:, :, shift : shift + width]
            window = np.packbits(bits, axis=-1, bitorder="big")
        # The DLP7000 reads a byte MSB first (leftmost mirror): always "big" here.
        # One call for the whole batch (each call is one parallel launch).
        self._counts[slots] = forward.superpixel_counts(np.ascontiguousarray(window), u, "big")
        self._valid[slots] = True
        if self._background_current():
            self._bgdot[slots] = forward.background_dots(self._counts, self._bg_ref, slots)

    def _background_current(self) -> bool:
        """True if ``_bgdot`` belongs to the scene's background as it is now; if not,
        recompute it for every converted slot and return False (under the lock)."""
        bg = self.scene.background
        ref = self._bg_ref
        if ref is not None and ref.shape == bg.shape and np.array_equal(ref, bg):
            return True
        self._bg_ref = bg.copy()
        done = np.flatnonzero(self._valid)
        bgdot = np.zeros(len(self._valid))  # a new array: a _volts outside the lock keeps the old
        bgdot[done] = forward.background_dots(self._counts, self._bg_ref, done)
        self._bgdot = bgdot
        return False

    def _volts(self, slots: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Forward model for displayed slots: one call over the whole count cache, with
        the background term from the per-slot cache (see :meth:`_background_current`)."""
        with self._lock:
            self._convert()
            self._background_current()
            counts, valid, bgdot = self._counts, self._valid, self._bgdot
            if slots.size == 0:
                return np.empty(0)
            cids = np.full(slots.shape, -1, dtype=np.int64)
            inside = (slots >= 0) & (slots < self._slot_cid.size)
            cids[inside] = self._slot_cid[slots[inside]]
            known = cids >= 0
            known[known] = valid[cids[known]]
            if not known.all():
                missing = np.unique(slots[~known])
                raise RuntimeError(f"the DMD shows slots never written: {missing[:5].tolist()}")
            self.stats["forward_calls"] += 1
        pd = self.photodiode
        return forward.buckets_binary(self.scene, counts, self.optics.upsample, cids, x, y,
                                      alpha=pd.alpha_v, dark=pd.dark_v, bgdot=bgdot)


# ================================================================ faults


class BenchFaults:
    """One place for fault injection.

    Each fake's own fault API is reachable as an attribute once :class:`SimRig`
    (or the caller) attached it: ``faults.dmd`` (AlpFake: ``remove``,
    ``remove_at_picture``, ``comm_error``, ``reserve_memory``),
    ``faults.daq`` (the DAQ fake's ``Faults``: ``stall``, ``drop_edges``,
    ``remove_device``), ``faults.stage`` (ZaberEmulator: ``silence``,
    ``inject_garbage``, ``corrupt_next_checksum``, ``stall_at``, ``limit_hit_at``,
    ``raise_flag``, ``vanish``) and ``faults.stage_port`` (ZaberPty: ``vanish``).
    The methods below are bench-time conveniences over them.
    """

    def __init__(self, bench: Bench) -> None:
        self._bench = bench
        self.dmd: Any = None
        self.daq: Any = None
        self.stage: Any = None
        self.stage_port: Any = None

    def _need(self, name: str) -> Any:
        fake = getattr(self, name)
        if fake is None:
            raise RuntimeError(f"no {name} fake is attached to this bench (use SimRig)")
        return fake

    def unplug_dmd(self, at: float | None = None) -> None:
        """The DMD controller goes away at bench time ``at`` (default now): its
        display stops then (no more sync edges) and every ALP call from then on
        returns ALP_DEVICE_REMOVED (the driver raises ``AlpDeviceLost``)."""
        b = self._bench
        t = b.clock.now() if at is None else float(at)
        fake = self._need("dmd")
        with b._lock:
            b._dmd_dead_from = min(b._dmd_dead_from, t)
            for run in b._runs:
                run.end = min(run.end, t)
        fake.unplug_at_time(t)

    def remove_daq(self, at: float | None = None) -> None:
        """The USB-6341 goes away at bench time ``at`` (-50405 from then on)."""
        self._need("daq").remove_device(self._bench.clock.now() if at is None else at)

    def drop_sync(self, t0: float, t1: float) -> None:
        """Sync edges in ``[t0, t1)`` do not reach the DAQ (loose cable)."""
        self._need("daq").drop_edges(t0, t1)

    def rewire_sync(self, line: str) -> None:
        """Move the DMD's sync cable to another DAQ terminal."""
        b = self._bench
        b.wiring = WiringConfig(line, b.wiring.trigger_in_line)

    def unplug_stage(self) -> None:
        """The stage's USB-serial adapter disappears."""
        if self.stage_port is not None:
            self.stage_port.vanish()
        else:
            self._need("stage").vanish()


# ================================================================ the rig


class SimRig:
    """Context manager: the three fakes on ``bench`` and the real drivers on them.

    Inside ``with SimRig(bench) as rig``: ``rig.dmd`` (an open ``AlpDmd`` on the
    ALP fake library, loaded by alp4lib; ``dmd_module`` names the simulated
    module, ``dmd_options`` are ``AlpDmd`` keywords such as ``bin_mode`` and
    ``row_window``), ``rig.daq`` (``Usb6341``; the DAQ
    fake is installed under ``nidaqmx.Task`` for the block), ``rig.stage`` (an
    open ``ZaberStage`` on a pty, or on the in-process URL handler with
    ``serial="url"``), ``rig.faults`` (= ``bench.faults``) and the fakes
    themselves (``rig.alp``, ``rig.daq_fake``, ``rig.emulator``).
    """

    def __init__(
        self,
        bench: Bench,
        *,
        daq_config: Any = None,
        stage_config: dict[str, Any] | None = None,
        emulator_settings: Any = None,
        serial: str = "pty",
        dmd_module: str = "V-7001",
        dmd_capacity: int | None = None,
        dmd_options: dict[str, Any] | None = None,
        daq_fake_kwargs: dict[str, Any] | None = None,
        real_stage: Any = None,
        real_stage_poll_s: float = 0.01,
    ) -> None:
        if serial not in ("pty", "url"):
            raise ValueError("serial must be 'pty' or 'url'")
        self.bench = bench
        self._daq_config = daq_config
        self._stage_config = dict(stage_config or {})
        self._emulator_settings = emulator_settings
        self._serial = serial
        self._dmd_module = dmd_module
        self._dmd_capacity = dmd_capacity
        self._dmd_options = dict(dmd_options or {})
        self._daq_fake_kwargs = dict(daq_fake_kwargs or {})
        self._real_stage = real_stage
        self._real_stage_poll_s = float(real_stage_poll_s)
        self._stack = contextlib.ExitStack()
        self.faults = bench.faults

    def __enter__(self) -> SimRig:
        from fsitrack.drivers.daq import ChannelConfig, DaqConfig, Usb6341
        from fsitrack.drivers.dmd import AlpDmd
        from fsitrack.drivers.stage import StageConfig, ZaberStage

        from .alp_fake import MODULES, AlpFake
        from .daq_interpreter import FakeDaqInterpreter, installed
        from .zaber_emulator import EmulatorSettings, ZaberEmulator

        b = self.bench
        st = self._stack
        try:
            # DMD: the ALP fake library, the real alp4lib loading it, the real driver calling it
            spec = MODULES[self._dmd_module]
            if self._dmd_capacity is not None:
                spec = dataclasses.replace(spec, memory_pictures=int(self._dmd_capacity))
            self.alp = AlpFake(b, spec)
            st.callback(self.alp.close)
            b.attach_dmd(self.alp)
            self.dmd = st.enter_context(AlpDmd(spec.alp_version, self.alp.lib_dir, clock=b.clock.now,
                                              sleep=b.clock.sleep, **self._dmd_options))
            # DAQ
            cfg = self._daq_config or DaqConfig(
                channel=ChannelConfig(b.photodiode.channel, "RSE", 5.0),
                sync_line=b.wiring.sync_line)
            device = cfg.channel.device
            self.daq_fake = FakeDaqInterpreter(b, device=device, **self._daq_fake_kwargs)
            st.enter_context(installed(self.daq_fake))
            b.faults.daq = self.daq_fake.faults
            self.daq = st.enter_context(Usb6341(cfg, clock=b.clock.now))
            # stage
            if self._real_stage is not None:
                self.stage = self._real_stage
                self.emulator = None
                self._feed_real_stage(st)
                return self
            settings = self._emulator_settings or EmulatorSettings()
            self.emulator = ZaberEmulator(b, settings)
            b.faults.stage = self.emulator
            if self._serial == "pty":
                from .zaber_pty import ZaberPty

                port = ZaberPty(self.emulator)
                url = port.start()
                st.callback(port.close)
                b.faults.stage_port = port
            else:
                from .zaber_url import register_emulator, unregister_emulator

                name = f"bench-{id(self)}"
                url = register_emulator(name, self.emulator)
                st.callback(unregister_emulator, name)
            values: dict[str, Any] = {"url": url, "microstep_mm": settings.microstep_mm,
                                      "travel_mm": settings.travel_mm}
            values.update(self._stage_config)
            self.stage = st.enter_context(
                ZaberStage(StageConfig(**values), clock=b.clock.now, sleep=b.clock.sleep))
        except BaseException:
            st.close()
            raise
        return self

    def _feed_real_stage(self, st: contextlib.ExitStack) -> None:
        """A real stage carries the simulated object: its polled position drives the scene.

        Needs the real-time bench clock (a real stage moves in real time).  The
        scene lags the stage by up to one poll period plus a serial round trip.
        """
        b = self.bench
        if isinstance(b.clock, FastClock):
            raise BenchConfigError("clock", "a real stage needs the realtime bench clock, not fast")
        stop = threading.Event()

        def feed() -> None:
            while not stop.wait(self._real_stage_poll_s):
                try:
                    mm = float(self._real_stage.position_mm())
                except Exception:  # the run's own stage calls report stage faults
                    continue
                t = b.clock.now()
                b.stage_moved(np.array([t]), np.array([mm]))
                b.forget_stage_before(t - 10.0)

        t = threading.Thread(target=feed, name="real-stage-feed", daemon=True)
        t.start()
        st.callback(lambda: (stop.set(), t.join(1.0)))

    def __exit__(self, *exc: object) -> None:
        clock = self.bench.clock
        if isinstance(clock, FastClock):
            clock.detach()
        self._stack.close()

    @property
    def clock(self) -> FastClock | RealTimeClock | Any:
        return self.bench.clock
