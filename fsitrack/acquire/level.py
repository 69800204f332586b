"""``fsitrack level``: the live photodiode level with the constant pattern, and thresholds from it.

A monitor run waits, with every mirror of the window on, until the background-subtracted
signal exceeds its entry threshold.  Which threshold fires where depends on levels nobody
sees before a run: the background, the noise, and the signal with the object in view.  This
measures them on the rig the runs use, under the run manager's one rig lease (a run and a
level measurement never hold the devices at once):

* the background level and its noise sigma with the stage where it is (or at
  ``background_mm``), the object out of view;
* with ``in_view_mm`` (or the rig's own ``view_mm``: the simulated bench knows where its
  object stands wholly in view) the level with the object in view, so the full-entry signal
  ``full_entry_v = in view - background`` a ``full`` threshold is a fraction of;
* the thresholds it suggests, each in volts: ``0.98full`` (fires once the object is whole in
  the field of view, as in the paper) and ``5sigma`` (fires on the first sliver of it).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from fsitrack.acquire.rig import OpenRig

#: What ``level`` suggests: the paper's full entry, and the noise floor's
SUGGESTED_FULL = 0.98
SUGGESTED_SIGMA = 5.0


def monitor_samples(rig: OpenRig, seconds: float) -> np.ndarray:
    """``seconds`` of the DAQ's monitor stream (its internal clock) with whatever the DMD shows."""
    rate = rig.monitor_rate_hz
    n = max(16, round(seconds * rate))
    rig.hold()
    acq = rig.daq.monitor(sample_rate_hz=rate)
    got: list[np.ndarray] = []
    held = 0
    try:
        with rig.clock.released():
            for block in acq.blocks():
                got.append(np.asarray(block.values, dtype=np.float64))
                held += block.values.size
                if held >= n:
                    break
    finally:
        rig.stop_acquisition(acq)
    return np.concatenate(got)[:n] if got else np.empty(0)


def measure_level(rig: OpenRig, *, seconds: float = 0.1, background_mm: float | None = None,
                  in_view_mm: float | None = None) -> dict[str, Any]:
    """The constant pattern's levels on an open rig (see the module's docstring); the stage is put
    back where it was."""
    rig.load_const(0xFF)
    stage = rig.stage
    start_mm = None
    if stage is not None:
        start_mm = float(stage.position_mm())
    view_mm = in_view_mm if in_view_mm is not None else rig.view_mm
    out: dict[str, Any] = {"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                           "seconds": seconds, "sample_rate_hz": rig.monitor_rate_hz,
                           "background_mm": None, "in_view_mm": None, "in_view_v": None,
                           "full_entry_v": None, "in_view_sigma": None}
    rig.dmd.start("const", loop=True)
    try:
        if stage is not None and background_mm is not None:
            stage.move_abs(float(background_mm))
        if stage is not None:
            out["background_mm"] = float(stage.position_mm())
        bg = monitor_samples(rig, seconds)
        level, noise = float(bg.mean()), float(bg.std())
        out.update(background_v=level, noise_v=noise, samples=int(bg.size))
        if stage is not None and view_mm is not None:
            stage.move_abs(float(view_mm))
            out["in_view_mm"] = float(stage.position_mm())
            seen = monitor_samples(rig, seconds)
            out["in_view_v"] = float(seen.mean())
            out["full_entry_v"] = out["in_view_v"] - level
            out["in_view_sigma"] = abs(out["full_entry_v"]) / max(noise, 1e-12)
    finally:
        rig.dmd.stop()
        if stage is not None and start_mm is not None:
            stage.move_abs(start_mm)
    out["suggested"] = suggestions(out["noise_v"], out["full_entry_v"])
    return out


def suggestions(noise_v: float, full_entry_v: float | None) -> dict[str, Any]:
    """Thresholds for these levels, each ``{"threshold": text, "volts": V, "fires": when}``."""
    sig = {"threshold": f"{SUGGESTED_SIGMA:g}sigma", "volts": SUGGESTED_SIGMA * noise_v,
           "fires": "on the first sliver of the object entering (the run then ends early)"}
    if full_entry_v is None:
        return {"sigma": sig, "full": None,
                "note": "no full-entry level: give in_view_mm, a stage position with the object wholly "
                        "in view, to measure it (and to allow a 'full' threshold)"}
    full = {"threshold": f"{SUGGESTED_FULL:g}full", "volts": SUGGESTED_FULL * abs(full_entry_v),
            "fires": "once the object is wholly in the field of view, as in the paper (recommended)"}
    sig["fraction_of_full"] = sig["volts"] / max(abs(full_entry_v), 1e-12)
    return {"sigma": sig, "full": full}


__all__ = ["SUGGESTED_FULL", "SUGGESTED_SIGMA", "measure_level", "monitor_samples", "suggestions"]
