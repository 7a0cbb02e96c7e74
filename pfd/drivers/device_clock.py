"""Host time of a device's readings from the device's own counter, free of delivery jitter.

A scanner numbers its scans, a Kinect stamps its frames in 0.125 ms ticks: either is a counter ``n`` that
runs at a nominal ``unit`` seconds per count, on a crystal that drifts slowly against the host's clock.
Each reading's arrival minus the link's least latency is an upper bound of when it was taken (USB and
the driver only ever delay), so the offset follows the lower envelope of ``arrival - latency - unit * n``
over a window, and the unit is the slope between the envelope minima of the window's two halves. The
stamps then show neither the scheduling nor the USB jitter of delivery; what remains of the arrivals
(:attr:`DeviceClock.lag`) is the delay past the least latency, for diagnostics. Pure: times come in.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

MAX_DRIFT = 0.005
"""Largest believable rate difference between a device's clock and the host's (crystals: ~1e-4)."""


class DeviceClock:
    """Maps a device counter to host time: ``stamp = offset + unit * n``, never decreasing.

    ``modulo`` is where the counter wraps; a counter that goes back by more than half of it is a
    restarted device, and the fit starts again. The unit is fitted once the window spans ``fit_span``
    counts (before, the nominal one is used).
    """

    def __init__(self, latency_s: float, unit_s: float, modulo: int, fit_span: float, window: int = 500) -> None:
        self.latency_s = latency_s
        self.nominal_unit = unit_s
        self.unit = unit_s
        self.modulo = modulo
        self.fit_span = fit_span
        self._n = np.zeros(window, dtype=np.float64)
        self._r = np.zeros(window, dtype=np.float64)
        self._count = 0
        self._last: int | None = None
        self._unwrapped = 0
        self._last_stamp = -math.inf
        self.lag = 0.0
        """The last reading's arrival after its stamp and the least latency (s): delivery jitter."""

    def stamp(self, counter: int, arrival: float) -> float:
        """When the reading with device counter ``counter`` that arrived at ``arrival`` was taken."""
        if self._last is not None:
            step = (counter - self._last) % self.modulo
            if step >= self.modulo // 2:  # the counter went back: the device restarted
                self._count = 0
                self._unwrapped = 0
            else:
                self._unwrapped += step
        self._last = counter
        size = self._n.size
        k = self._count % size
        self._n[k] = self._unwrapped
        self._r[k] = arrival - self.latency_s
        self._count += 1
        n, r = (self._n, self._r) if self._count >= size else (self._n[: self._count], self._r[: self._count])
        self.unit = self._fit_unit(n, r)
        offset = float(np.min(r - self.unit * n))
        stamp = max(offset + self.unit * self._unwrapped, self._last_stamp)
        self._last_stamp = stamp
        self.lag = arrival - self.latency_s - stamp
        return stamp

    def _fit_unit(self, n: NDArray[np.float64], r: NDArray[np.float64]) -> float:
        """Slope of the lower envelope; the nominal unit until the window spans fit_span counts."""
        order = np.argsort(n)  # the ring buffer's oldest entry is not at index 0
        n, r = n[order], r[order]
        if n.size < 4 or n[-1] - n[0] < self.fit_span:
            return self.nominal_unit
        half = n.size // 2
        resid = r - self.nominal_unit * n
        a = int(np.argmin(resid[:half]))
        b = half + int(np.argmin(resid[half:]))
        if n[b] - n[a] < self.fit_span / 2:
            return self.nominal_unit
        slope = self.nominal_unit + (resid[b] - resid[a]) / (n[b] - n[a])
        lo, hi = (1 - MAX_DRIFT) * self.nominal_unit, (1 + MAX_DRIFT) * self.nominal_unit
        return float(np.clip(slope, lo, hi))
