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

Pure code over one candidate's points: the rules and their reasons are here, the tests run compiled
(:func:`pfd.perception.kernels.judge_shape`); see :mod:`pfd.perception.detector` for how candidates are
found.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pfd.perception import kernels
from pfd.perception.kernels import ShapeRules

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


FLAT_BAND_LOW = 0.45
FLAT_BIN = 0.05
FLAT_MIN_BINS = 4
FLAT_MIN_POINTS = 5
FLAT_RMS = 0.008
FLAT_MIN_SIZE = 0.3
"""The body from FLAT_BAND_LOW of the height to the top of the torso band is a flat face when its points,
averaged over FLAT_BIN (m) strips across the line of sight (at least FLAT_MIN_BINS strips of
FLAT_MIN_POINTS), lie within FLAT_RMS (m) RMS of one plane, over at least FLAT_MIN_SIZE (m) in height and
across: a chest seen from close by is flat over a hand's width."""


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


_RULES = ShapeRules(
    head_band=HEAD_BAND, min_head_width=MIN_HEAD_WIDTH, max_head_width=MAX_HEAD_WIDTH,
    shoulder_top=SHOULDER_BAND[0], shoulder_bottom=SHOULDER_BAND[1], shoulder_step=SHOULDER_STEP,
    min_shoulder_width=MIN_SHOULDER_WIDTH, torso_low=TORSO_BAND[0], torso_high=TORSO_BAND[1], torso_bin=TORSO_BIN,
    torso_fill=TORSO_FILL, max_head_offset=MAX_HEAD_OFFSET, leg_low=LEG_BAND[0], leg_high=LEG_BAND[1],
    leg_min_points=LEG_MIN_POINTS, leg_min_span=LEG_MIN_SPAN, min_leg_width=MIN_LEG_WIDTH, run_bin=RUN_BIN,
    run_gap=RUN_GAP, flat_band_low=FLAT_BAND_LOW, flat_bin=FLAT_BIN, flat_min_bins=FLAT_MIN_BINS,
    flat_min_points=FLAT_MIN_POINTS, flat_rms=FLAT_RMS, flat_min_size=FLAT_MIN_SIZE,
)

_REASONS = {
    kernels.HEAD_TOO_WIDE: "top {a:.2f} m wide: no head",
    kernels.HEAD_TOO_NARROW: "top {a:.2f} m wide: a pole or a hand, no head",
    kernels.NO_SHOULDERS: "no shoulders",
    kernels.SHOULDERS_TOO_NARROW: "shoulders {a:.2f} m wide",
    kernels.NO_RIGHT_SHOULDER: "no shoulder on the right of the head",
    kernels.NO_LEFT_SHOULDER: "no shoulder on the left of the head",
    kernels.SHOULDERS_NOT_WIDER: "shoulders {a:.2f} m no wider than the head ({b:.2f} m)",
    kernels.TORSO_SPARSE: "torso in {a:.0f} of {b:.0f} height bins",
    kernels.HEAD_BESIDE_TORSO: "top {a:.2f} m beside the torso: no head on it",
    kernels.POLE_LEGS: "legs {a:.2f} m wide: a pole",
    kernels.FLAT_FACE: "a flat face ({cm:.1f} cm RMS): furniture or a machine",
}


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
    rest is judged again. The tests run compiled (:mod:`pfd.perception.kernels`), in the order above.
    """
    code, a, b, top = kernels.judge_shape(_RULES, height, lateral, radial, cut_left, cut_right, seen_above)
    if code == kernels.SHAPE_OK:
        return UpperBody(top, a, b)
    return _REASONS[code].format(a=a, b=b, cm=a * 100)
