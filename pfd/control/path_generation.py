"""Path generation from person positions in F0 (section III-D): filter, smooth, interpolate.

Each observation goes through three incremental stages, so the follower's buffer grows as the person walks:

a. :class:`PositionFilter` drops implausible and redundant positions (speed, acceleration, jitter);
b. :class:`CentredMovingAverage` smooths the accepted positions (span 5 in the paper);
c. :class:`BSplineResampler` runs a uniform cubic B-spline through the smoothed points, used as control
   points, and emits points at equal arc length (2 cm in the paper), which the follower needs.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike

from pfd.config import PathConfig
from pfd.errors import ConfigError
from pfd.geometry import FloatArray

_EMPTY = np.zeros((0, 2))

STANDING_S = 1.0
"""A person whose position stays within the jitter radius this long (s) has stopped (see PathGenerator.add):
slower than a walk (0.15 m/s at the default jitter radius)."""

# Uniform cubic B-spline basis: a segment is [1, u, u^2, u^3] @ _BASIS @ (4 control points).
_BASIS = np.array(
    [
        [1.0, 4.0, 1.0, 0.0],
        [-3.0, 0.0, 3.0, 0.0],
        [3.0, -6.0, 3.0, 0.0],
        [-1.0, 3.0, -3.0, 1.0],
    ]
) / 6.0


def bspline_segment(control: ArrayLike, u: ArrayLike) -> FloatArray:
    """Points of the uniform cubic B-spline segment over 4 control points at parameters ``u`` in [0, 1]."""
    c = np.asarray(control, dtype=float)
    uu = np.asarray(u, dtype=float)[:, None]
    powers = np.hstack([np.ones_like(uu), uu, uu * uu, uu * uu * uu])
    return powers @ _BASIS @ c


@dataclass(frozen=True)
class FilterCounts:
    """How many observations each rule of the position filter decided on."""

    accepted: int = 0
    invalid: int = 0  # non-finite time or coordinates
    stale: int = 0  # not later than the last accepted point
    jitter: int = 0
    speed: int = 0
    accel: int = 0
    reseeds: int = 0  # restarts from a consistent run of rejected points (each also counted as accepted)


class PositionFilter:
    """The paper's three rules on raw person positions, each against the last *accepted* points.

    For an observation p at time t, with (p1, t1) the last accepted point and (p0, t0) the one before:

    * jitter: ignored if ``|p - p1| <= jitter_radius`` (against the last accepted point, not the last
      observation, or a slow walk sampled at 30 Hz would never leave the radius);
    * speed: ignored if ``|p - p1| / (t - t1) > max_speed``. The elapsed time is that since p1, so after
      a long loss of track a genuine far-away position passes;
    * acceleration: ignored if ``|v - v1| / ((t - t0) / 2) > max_accel`` with ``v = (p - p1)/(t - t1)``
      and ``v1 = (p1 - p0)/(t1 - t0)`` (the finite difference between the two intervals' midpoints);
      skipped until two points are accepted.

    Outliers are never accepted, so they cannot move the reference. What could lock the filter is a bad
    reference itself (the first point was an outlier, or the person really moved faster than allowed):
    then every later point fails the speed or acceleration rule. So the rejected points are chained while
    they agree with each other (speed rule between successive ones); once ``reseed_after`` of them in a
    row agree, the filter restarts from the newest one.
    """

    def __init__(self, cfg: PathConfig) -> None:
        self._cfg = cfg
        self.reset()

    def reset(self) -> None:
        self._history: deque[tuple[float, FloatArray]] = deque(maxlen=2)
        self._chain: list[tuple[float, FloatArray]] = []
        self._counts: dict[str, int] = {f.name: 0 for f in fields(FilterCounts)}
        self.last_rule = ""  # the rule that rejected the last observation ("" if it was accepted)

    @property
    def counts(self) -> FilterCounts:
        return FilterCounts(**self._counts)

    def accept(self, t: float, point: FloatArray) -> bool:
        """Whether the observation passes; an accepted one becomes the new reference."""
        if not (math.isfinite(t) and np.all(np.isfinite(point))):
            return self._reject("invalid")
        if not self._history:
            return self._take(t, point)
        t1, p1 = self._history[-1]
        if t <= t1:
            return self._reject("stale")
        step = float(np.hypot(*(point - p1)))
        if step <= self._cfg.jitter_radius:
            return self._reject("jitter")
        rule = self._violated_rule(t, point, t1, p1, step)
        if rule is None:
            return self._take(t, point)
        if self._extend_chain(t, point) >= self._cfg.reseed_after:
            self._history.clear()
            self._counts["reseeds"] += 1
            return self._take(t, point)
        return self._reject(rule)

    def _violated_rule(self, t: float, p: FloatArray, t1: float, p1: FloatArray, step: float) -> str | None:
        cfg = self._cfg
        if step / (t - t1) > cfg.max_speed:
            return "speed"
        if len(self._history) == 2:
            t0, p0 = self._history[0]
            accel = np.hypot(*((p - p1) / (t - t1) - (p1 - p0) / (t1 - t0))) / ((t - t0) / 2.0)
            if accel > cfg.max_accel:
                return "accel"
        return None

    def _extend_chain(self, t: float, p: FloatArray) -> int:
        """Add a rejected point to the chain of mutually consistent rejections; the chain's length."""
        if self._chain:
            tc, pc = self._chain[-1]
            if t > tc and np.hypot(*(p - pc)) / (t - tc) <= self._cfg.max_speed:
                self._chain.append((t, p))
                return len(self._chain)
        self._chain = [(t, p)]
        return 1

    @property
    def last_accepted(self) -> tuple[float, FloatArray] | None:
        """The reference: the last accepted (time, point), None before the first."""
        return self._history[-1] if self._history else None

    def _take(self, t: float, p: FloatArray) -> bool:
        self._history.append((t, p))
        self._chain = []
        self._counts["accepted"] += 1
        self.last_rule = ""
        return True

    def _reject(self, rule: str) -> bool:
        self._counts[rule] += 1
        self.last_rule = rule
        return False


class CentredMovingAverage:
    """Centred moving average of an odd span over a stream of points.

    Point i is the mean of points i-h .. i+h (h = span // 2), emitted once point i+h has arrived. At the
    start the window shrinks symmetrically (point i < h averages points 0 .. 2i), so the first point is
    passed through unchanged: the path starts where the person was first seen.
    """

    def __init__(self, span: int) -> None:
        if span < 1 or span % 2 == 0:
            raise ConfigError("<config>", "path.smoothing_span", f"must be a positive odd number (got {span})")
        self._half = span // 2
        self.reset()

    def reset(self) -> None:
        self._window: deque[FloatArray] = deque(maxlen=2 * self._half + 1)
        self._n = 0

    def push(self, point: FloatArray) -> FloatArray | None:
        """Add a point; the smoothed point completed by it, if any."""
        self._window.append(point)
        newest = self._n
        self._n += 1
        # Steady state: the window holds points newest-2h .. newest. At the start (newest < 2h) it holds
        # points 0 .. newest, which is the shrunk window of point newest/2 when newest is even.
        if newest >= 2 * self._half or newest % 2 == 0:
            return np.mean(self._window, axis=0)
        return None

    def flush(self, point: FloatArray) -> list[FloatArray]:
        """The smoothed points still held back, completed as if the stream stayed at ``point`` (its last
        point), ending on it."""
        out = []
        for _ in range(2 * self._half):
            smoothed = self.push(point)
            if smoothed is not None:
                out.append(smoothed)
        return out + [point]


class BSplineResampler:
    """Uniform cubic B-spline through a stream of control points, emitted at equal arc length.

    The first control point is repeated three times, which clamps the curve to start exactly on it; each
    new control point completes one more segment. Arc length is measured on a dense sampling of each
    segment and inverted by interpolation in the parameter, so emitted points lie exactly on the curve;
    the arc length left over after the last emitted point is carried into the next segment, so the
    spacing stays uniform across segments and calls.
    """

    def __init__(self, spacing: float) -> None:
        if spacing <= 0:
            raise ValueError("spacing must be positive")
        self._spacing = spacing
        self.reset()

    def reset(self) -> None:
        self._control: deque[FloatArray] = deque(maxlen=4)
        self._since_last = 0.0  # arc length from the last emitted point to the end of the curve so far

    def push(self, control: FloatArray) -> FloatArray:
        """Add a control point; the newly emitted curve points, (K, 2)."""
        if not self._control:
            self._control.extend([control, control, control])
            self._since_last = 0.0
            return control[None, :].copy()
        self._control.append(control)
        return self._resample(np.array(self._control))

    def end_at(self, control: FloatArray) -> FloatArray:
        """Add ``control`` as the last control point, repeated so that the curve ends exactly on it (as
        the first is, to start on it); the newly emitted points."""
        out = [self.push(control) for _ in range(3)]
        return np.vstack(out) if out else _EMPTY.copy()

    def _resample(self, ctrl: FloatArray) -> FloatArray:
        polygon = float(np.sum(np.hypot(*np.diff(ctrl, axis=0).T)))  # bounds the segment's length
        n = max(16, int(math.ceil(polygon / (self._spacing / 8.0))))
        u = np.linspace(0.0, 1.0, n + 1)
        dense = bspline_segment(ctrl, u)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
        first = self._spacing - self._since_last
        targets = np.arange(first, s[-1] + 1e-12, self._spacing)
        self._since_last = s[-1] - targets[-1] if len(targets) else self._since_last + s[-1]
        if not len(targets):
            return _EMPTY.copy()
        return bspline_segment(ctrl, np.interp(targets, s, u))


class PathGenerator:
    """Person positions in F0 in, evenly spaced path points for the follower out (section III-D)."""

    def __init__(self, cfg: PathConfig) -> None:
        self._filter = PositionFilter(cfg)
        self._smoother = CentredMovingAverage(cfg.smoothing_span)
        self._spline = BSplineResampler(cfg.spacing)
        self._chunks: list[FloatArray] = []
        self._ended = False

    def reset(self) -> None:
        """Start a new path."""
        self._filter.reset()
        self._smoother.reset()
        self._spline.reset()
        self._chunks = []
        self._ended = False

    @property
    def counts(self) -> FilterCounts:
        """Decisions of the position filter so far."""
        return self._filter.counts

    @property
    def path(self) -> FloatArray:
        """Every point emitted since the last reset, (N, 2)."""
        if len(self._chunks) > 1:
            self._chunks = [np.vstack(self._chunks)]
        return self._chunks[0].copy() if self._chunks else _EMPTY.copy()

    def add(self, t: float, point_f0: ArrayLike) -> FloatArray:
        """Feed one person position (F0, metres) observed at time ``t``; the path points it adds, (K, 2).

        The path trails the newest accepted position by half the smoothing span and one spline segment
        (in accepted points); the distance from its end to the person is for the caller to bridge. A
        person who stays within the jitter radius for STANDING_S has stopped: the path is then completed
        to where they stand (the smoothing and the spline ended on that point), so a robot far behind
        someone who stopped, or who was found again further on after a loss, does not stop at an end of
        the path that trails them by metres.
        """
        p = np.array(point_f0, dtype=float).reshape(-1)
        if p.shape != (2,):
            raise ValueError(f"expected a 2D point, got shape {np.shape(point_f0)}")
        if not self._filter.accept(t, p):
            last = self._filter.last_accepted
            if self._filter.last_rule == "jitter" and not self._ended and last is not None and t - last[0] >= STANDING_S:
                return self._end_at(last[1])
            return _EMPTY.copy()
        if self._ended:  # walking on from where the path was ended: a new start there
            self._smoother.reset()
            self._ended = False
        smoothed = self._smoother.push(p)
        if smoothed is None:
            return _EMPTY.copy()
        new = self._spline.push(smoothed)
        if len(new):
            self._chunks.append(new)
        return new

    def _end_at(self, point: FloatArray) -> FloatArray:
        """Complete the path to ``point``, where the person stands."""
        self._ended = True
        pieces = [self._spline.push(q) for q in self._smoother.flush(point)[:-1]] + [self._spline.end_at(point)]
        new = np.vstack(pieces) if pieces else _EMPTY.copy()
        if len(new):
            self._chunks.append(new)
        return new
