"""What makes a cluster of points a person: a head above wider shoulders on a body of a person's width.

Height alone lets through office chairs, cabinets, floor lamps, coat stands and robots; a footprint
limit rejects people with an arm out. A person is judged instead by the silhouette of the upper body,
measured across the line of sight (so it does not matter which way they face):

- a head: the top ``HEAD_BAND`` of the points, between ``MIN_HEAD_WIDTH`` and ``MAX_HEAD_WIDTH`` wide
  (a wall, a shelf or a backrest is wider; a raised hand or a pole is narrower);
- shoulders: the band ``SHOULDER_BAND`` below the top is wider than the head by ``SHOULDER_STEP``
  (seen from the side, the chest's depth still exceeds the head's; a bent or tilted head may sit over
  one shoulder, so the sides are not judged one by one, unless one is out of the image);
- a torso under the head: points of the body in most of the height bins between half the height and the
  shoulders (furniture in front may hide the legs, nothing hides the torso of a person in view), their
  middle at most ``MAX_HEAD_OFFSET`` across from the head's;
- legs, if seen, not a pole: points low on the body are at least ``MIN_LEG_WIDTH`` wide;
- no flat face: the torso band is not one plane (a cabinet's or a robot's front is; a body, its folds
  and its arms are not, by 1-2 cm even at 4 m, in the mean over a hand's width).

Pure array code over one candidate's points; see :mod:`pfd.perception.detector` for how candidates
are found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

HEAD_BAND = 0.12
"""The head is judged on the points this far (m) below the top: the skull above the ears."""

MIN_HEAD_WIDTH = 0.09
MAX_HEAD_WIDTH = 0.45
"""Width of the head band across the line of sight (m): a head with its hair (0.15-0.25 m), and a hand or
a forearm raised beside it (waving, hands on the head, an arm over the head)."""

SHOULDER_BAND = (0.24, 0.42)
"""The shoulders lie between these depths (m) below the top of the head (a 1.50 m and a 1.95 m adult)."""

SHOULDER_STEP = 0.02
"""The shoulders are at least this much (m) wider than the head, unless the body runs off the image (from
the side, a 0.19-0.21 m head over a 0.22-0.26 m chest with the arms beside it) ..."""

MIN_SHOULDER_WIDTH = 0.15
"""... and are at least this wide (m) in all (a slim chest seen from the side, 4 m away, less the flying
pixels dropped at its outline)."""

TORSO_BAND = (0.5, 0.75)
"""The torso spans these fractions of the person's height ..."""

TORSO_BIN = 0.05
TORSO_FILL = 0.6
"""... and at least this fraction of its TORSO_BIN (m) height bins hold points of the body."""

MAX_HEAD_OFFSET = 0.4
"""The head is over the torso: the middle of the torso band is at most this far (m) across from it
(a person leaning or bending sideways); pieces of furniture and clutter are not so arranged."""

LEG_BAND = (0.15, 0.4)
"""Legs are judged between these fractions of the height, when at least LEG_MIN_POINTS are seen over at
least LEG_MIN_SPAN of the band (not just a sliver at the bottom of the image) ..."""

LEG_MIN_POINTS = 8
LEG_MIN_SPAN = 0.5

MIN_LEG_WIDTH = 0.08
"""... and there they are at least this wide in all (m): two legs, or one seen from the side, not a pole."""

RUN_BIN = 0.02
RUN_GAP = 2
"""Widths are measured on runs of RUN_BIN (m) bins across the line of sight, bridging gaps of up to RUN_GAP
empty bins: the head is the run of the head band with the most points, and a hand beside it does not
widen it; the shoulders are the run below it."""


FLAT_BIN = 0.05
FLAT_MIN_BINS = 4
FLAT_MIN_POINTS = 5
FLAT_RMS = 0.008
FLAT_MIN_SIZE = 0.3
"""The torso band is a flat face when its points, averaged over FLAT_BIN (m) strips across the line of
sight (at least FLAT_MIN_BINS strips of FLAT_MIN_POINTS), lie within FLAT_RMS (m) RMS of one plane, over
at least FLAT_MIN_SIZE (m) in height and across: a chest seen from close by is flat over a hand's width."""


@dataclass(frozen=True)
class UpperBody:
    """A candidate's measurements (m): its top, and its head and shoulder widths across the line of sight."""

    top: float
    head_width: float
    shoulder_width: float


def order_statistic(a: NDArray[np.floating], q: float) -> float:
    """The value at fraction ``q`` of the sorted non-empty ``a`` (no interpolation): a median or a quantile
    at one partition's cost, without numpy's checks for NaN, which the detector's points never hold."""
    k = min(len(a) - 1, max(0, int(q * (len(a) - 1) + 0.5)))
    return float(np.partition(a, k)[k])


def _bins(a: NDArray[np.floating]) -> tuple[NDArray[np.intp], int]:
    """Points of the non-empty ``a`` per RUN_BIN bin, from the lowest bin, and that bin's index."""
    b = np.floor(a / RUN_BIN).astype(np.intp)
    lo_bin = int(b.min())
    counts = np.bincount(b - lo_bin)
    return counts, lo_bin


def _runs(counts: NDArray[np.intp]) -> list[tuple[int, int, int]]:
    """Runs of occupied bins (gaps of up to RUN_GAP bridged): (first bin, last bin, points), in order."""
    filled = np.flatnonzero(counts)
    breaks = np.flatnonzero(np.diff(filled) > RUN_GAP + 1)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks, [len(filled) - 1]])
    return [(int(filled[i]), int(filled[j]), int(counts[filled[i] : filled[j] + 1].sum())) for i, j in zip(starts, stops)]


def _head_run(a: NDArray[np.floating]) -> tuple[float, float, float]:
    """The head across the line of sight: the lowest and highest of the head band's points in the run that
    holds most of them (a hand or a forearm beside the head holds fewer), and their median."""
    counts, lo_bin = _bins(a)
    first, last, _ = max(_runs(counts), key=lambda r: r[2])
    inside = a[(a >= (first + lo_bin) * RUN_BIN) & (a < (last + lo_bin + 1) * RUN_BIN)]
    return float(inside.min()), float(inside.max()), order_statistic(inside, 0.5)


def _run_around(a: NDArray[np.floating], centre: float) -> tuple[float, float]:
    """(lowest, highest) of the points of ``a`` in the run that holds ``centre``, or the run nearest to it."""
    counts, lo_bin = _bins(a)
    c = math.floor(centre / RUN_BIN) - lo_bin
    first, last, _ = min(_runs(counts), key=lambda r: 0 if r[0] <= c <= r[1] else min(abs(r[0] - c), abs(r[1] - c)))
    inside = a[(a >= (first + lo_bin) * RUN_BIN) & (a < (last + lo_bin + 1) * RUN_BIN)]
    return float(inside.min()), float(inside.max())


def judge(
    height: NDArray[np.floating],
    lateral: NDArray[np.floating],
    radial: NDArray[np.floating],
    cut_left: bool = False,
    cut_right: bool = False,
    seen_above: float = 0.0,
) -> UpperBody | str:
    """Judge one candidate from its points' heights above the floor, positions across the line of sight
    (``lateral``, m, increasing to the left) and along it (``radial``, m). ``cut_left`` / ``cut_right``:
    the body runs off that side of the image, so it may be wider there than seen; ``seen_above``: the body
    below this height (m) is below the bottom of the image, so only the torso above it is judged. Returns
    the measurements, or why it is not a person.

    A hand raised over the head is the top of a person: when the top is no head or has no shoulders, the
    points over the shoulders' height in the top's own strip (the raised arm) are set aside once and the
    rest is judged again.
    """
    first = _judge(height, lateral, radial, cut_left, cut_right, seen_above)
    if not isinstance(first, _UpperFailure):
        return first
    top = float(height.max())
    lo, hi, _ = _head_run(lateral[height >= top - HEAD_BAND])
    arm = (height > top - SHOULDER_BAND[1]) & (lateral >= lo) & (lateral < hi)
    rest = ~arm
    if not rest.any() or not arm.any():
        return str(first)
    second = _judge(height[rest], lateral[rest], radial[rest], cut_left, cut_right, seen_above)
    return second if isinstance(second, UpperBody) else str(first)


class _UpperFailure(str):
    """A reason found at the head or the shoulders: perhaps only a raised arm's."""


def _judge(
    height: NDArray[np.floating],
    lateral: NDArray[np.floating],
    radial: NDArray[np.floating],
    cut_left: bool,
    cut_right: bool,
    seen_above: float,
) -> UpperBody | str:
    top = float(height.max())
    head = height >= top - HEAD_BAND
    h_lo, h_hi, centre = _head_run(lateral[head])
    head_width = h_hi - h_lo
    if head_width > MAX_HEAD_WIDTH:
        return _UpperFailure(f"top {head_width:.2f} m wide: no head")
    if head_width < MIN_HEAD_WIDTH:
        return _UpperFailure(f"top {head_width:.2f} m wide: a pole or a hand, no head")
    shoulders = (height <= top - SHOULDER_BAND[0]) & (height >= top - SHOULDER_BAND[1])
    if np.count_nonzero(shoulders) < 4:
        return _UpperFailure("no shoulders")
    s_lo, s_hi = _run_around(lateral[shoulders], centre)
    width = s_hi - s_lo
    if width < MIN_SHOULDER_WIDTH:
        return _UpperFailure(f"shoulders {width:.2f} m wide")
    if cut_left or cut_right:  # one side is out of view: the other must show a shoulder beside the head
        if cut_left and s_lo > h_lo - SHOULDER_STEP / 2:
            return _UpperFailure("no shoulder on the right of the head")
        if cut_right and s_hi < h_hi + SHOULDER_STEP / 2:
            return _UpperFailure("no shoulder on the left of the head")
    elif width < head_width + SHOULDER_STEP:
        return _UpperFailure(f"shoulders {width:.2f} m no wider than the head ({head_width:.2f} m)")
    lo, hi = max(TORSO_BAND[0] * top, seen_above), TORSO_BAND[1] * top
    if hi - lo >= TORSO_BIN:  # else the torso is below the image (a person close by): head and shoulders tell
        n_bins = max(1, int(round((hi - lo) / TORSO_BIN)))
        torso = (height >= lo) & (height < hi)
        filled = np.count_nonzero(np.bincount(((height[torso] - lo) / (hi - lo) * n_bins).astype(np.intp), minlength=n_bins))
        if filled < TORSO_FILL * n_bins:
            return f"torso in {filled} of {n_bins} height bins"
        offset = order_statistic(lateral[torso], 0.5) - centre
        if abs(offset) > MAX_HEAD_OFFSET:
            return f"top {abs(offset):.2f} m beside the torso: no head on it"
    legs = (height >= LEG_BAND[0] * top) & (height < LEG_BAND[1] * top)
    seen = height[legs]
    if seen_above <= LEG_BAND[0] * top and len(seen) >= LEG_MIN_POINTS and float(seen.max() - seen.min()) >= LEG_MIN_SPAN * (LEG_BAND[1] - LEG_BAND[0]) * top:
        seen_legs = lateral[legs]
        l_lo, l_hi = order_statistic(seen_legs, 0.05), order_statistic(seen_legs, 0.95)
        if l_hi - l_lo < MIN_LEG_WIDTH:
            return f"legs {l_hi - l_lo:.2f} m wide: a pole"
    band = (height >= 0.45 * top) & (height < TORSO_BAND[1] * top)
    flat = _flatness(lateral[band], height[band], radial[band])
    if flat is not None and flat < FLAT_RMS:
        return f"a flat face ({flat * 100:.1f} cm RMS): furniture or a machine"
    return UpperBody(top, head_width, width)


def _flatness(lateral: NDArray[np.floating], height: NDArray[np.floating], radial: NDArray[np.floating]) -> float | None:
    """RMS (m) of the strip means of the points' distances from their least-squares plane, None if too few."""
    if len(lateral) < FLAT_MIN_BINS * FLAT_MIN_POINTS or float(np.ptp(height)) < FLAT_MIN_SIZE:
        return None
    m = np.empty((3, len(lateral)))
    m[0] = 1.0
    m[1] = lateral
    m[2] = height
    try:
        coef = np.linalg.solve(m @ m.T, m @ radial.astype(np.float64))
    except np.linalg.LinAlgError:  # all points in one vertical line: no face at all
        return None
    residual = radial - coef @ m
    strip = np.floor(lateral / FLAT_BIN).astype(np.intp)
    strip -= strip.min()
    counts = np.bincount(strip)
    sums = np.bincount(strip, residual)
    full = counts >= FLAT_MIN_POINTS
    if np.count_nonzero(full) < FLAT_MIN_BINS or np.ptp(np.flatnonzero(full)) + 1 < FLAT_MIN_SIZE / FLAT_BIN:
        return None
    means = sums[full] / counts[full]
    return float(np.sqrt(np.mean(means * means)))
