"""The armed photodiode stream's recent samples, for the live snapshot and the trigger record.

While a monitor run is armed the DAQ samples the photodiode on its internal clock (100 kS/s by
default) and the run waits for the threshold crossing.  :class:`MonitorTrace` keeps the newest
``capacity`` samples in one ring buffer allocated when the run arms: the acquisition writes
each block into it with at most two slice copies (no allocation per block or per sample, no
list growing), the snapshot thread reads a copy of it under a lock held only for those
copies, and reduces the copy to a min/max envelope outside the lock (:meth:`to_json`), so the
page can draw half a second of 100 kS/s in a few hundred points.  Nothing the view does
reaches this: the view asks the daemon for snapshots, the snapshot thread fills them.
"""

from __future__ import annotations

import threading
import time

import numpy as np

#: Seconds of the armed stream the live snapshot shows (the ring's length at the monitor rate).
TRACE_VIEW_S = 0.5
#: Envelope bins in the snapshot (each a min and a max): about one per pixel of the page's plot.
TRACE_BINS = 400


class MonitorTrace:
    """A ring of the newest ``capacity`` monitor samples (V) at ``rate_hz``.

    Written by one thread (:meth:`write`, :meth:`set_level`, :meth:`crossed`), read by any
    (:meth:`recent`, :meth:`to_json`).  ``written`` counts every sample ever written: the
    monitor stream's sample index of the next one.
    """

    def __init__(self, rate_hz: float, capacity: int | None = None) -> None:
        self.rate_hz = float(rate_hz)
        self.capacity = int(capacity if capacity is not None else max(1, round(TRACE_VIEW_S * rate_hz)))
        if self.capacity < 1:
            raise ValueError(f"MonitorTrace capacity must be at least 1, got {self.capacity}")
        self._buf = np.zeros(self.capacity)
        self._lock = threading.Lock()
        self.written = 0
        self.level_v: float | None = None
        self.noise_v: float | None = None
        self.threshold_v: float | None = None
        self.cross_index: int | None = None
        #: the longest time :meth:`write` waited for the lock (a reader copying the ring), s
        self.write_wait_max_s = 0.0
        self._doc: tuple[tuple, dict] | None = None  # (key, doc): the envelope of a ring unchanged

    def write(self, values: np.ndarray) -> None:
        """Append a block (the newest ``capacity`` of it when it is longer than the ring)."""
        v = values[-self.capacity:]
        k = v.shape[0]
        t0 = time.perf_counter()
        with self._lock:
            self.write_wait_max_s = max(self.write_wait_max_s, time.perf_counter() - t0)
            i = (self.written + values.shape[0] - k) % self.capacity  # a long block: its newest part
            first = min(k, self.capacity - i)
            self._buf[i:i + first] = v[:first]
            if first < k:
                self._buf[:k - first] = v[first:]
            self.written += values.shape[0]

    def set_level(self, level_v: float, noise_v: float, threshold_v: float) -> None:
        self.level_v, self.noise_v, self.threshold_v = float(level_v), float(noise_v), float(threshold_v)

    def crossed(self, index: int) -> None:
        """The threshold crossing was at monitor sample ``index``."""
        self.cross_index = int(index)

    def recent(self, n: int | None = None) -> np.ndarray:
        """A copy of the newest ``n`` samples held (all held by default), oldest first."""
        with self._lock:
            held = min(self.written, self.capacity)
            n = held if n is None else max(0, min(int(n), held))
            end = self.written % self.capacity
            start = end - n
            if start >= 0:
                return self._buf[start:end].copy()
            return np.concatenate((self._buf[start:], self._buf[:end]))

    def to_json(self, bins: int = TRACE_BINS) -> dict:
        """The newest samples as a min/max envelope of at most ``bins`` bins, with what the page
        needs to draw them: ``first_index`` (monitor sample index of the first bin's first
        sample), ``bin_samples``, ``rate_hz``, ``end_index`` (one past the newest sample), the
        level, noise and threshold once measured (V), ``cross_index`` once crossed."""
        key = (self.written, self.level_v, self.cross_index, bins)
        cached = self._doc
        if cached is not None and cached[0] == key:
            return cached[1]
        v = self.recent()
        end = self.written
        per = max(1, -(-v.size // bins))  # ceil: at most `bins` bins
        n_bins = v.size // per
        v = v[v.size - n_bins * per:].reshape(n_bins, per)  # whole bins, the newest kept
        doc = {"rate_hz": self.rate_hz, "end_index": end, "first_index": end - n_bins * per,
               "bin_samples": per, "min_v": np.round(v.min(axis=1), 7).tolist() if n_bins else [],
               "max_v": np.round(v.max(axis=1), 7).tolist() if n_bins else [],
               "level_v": self.level_v, "noise_v": self.noise_v, "threshold_v": self.threshold_v,
               "cross_index": self.cross_index}
        self._doc = (key, doc)
        return doc
