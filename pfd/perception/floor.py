"""The floor plane under a depth camera, from the mount's prior and the frame's own points.

The mount gives the camera's height and pitch, but a few degrees of mount error, a mast leaning on a
ramp or the pan-tilt unit's own tilt turn a wall 4 m away into something 2 m tall, and a camera height
off by 0.2 m makes every person 0.2 m taller. So every frame's floor is fitted: a RANSAC search over
planes the prior allows (normal within ``floor_max_tilt_error_deg`` of the mount's, height within
``floor_max_height_error``), scored by the points on the plane less those below it (nothing is seen
through a floor, so a table top or a sofa seat, with the floor below it, loses), then a least-squares
refinement on the inliers. When too little floor is in view the prior is kept.

Pure and deterministic: the hypotheses come from a fixed table, not a random generator, so the same
frame always gives the same floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from pfd.config import DetectorConfig
from pfd.perception.kernels import plane_extent, plane_moments, vote_histogram

SAMPLE_SIZE = 600
"""Points the plane search votes with (a deterministic subsample of the frame's valid points) ..."""

REFINE_SIZE = 6000
"""... and the least-squares refinement fits (1 cm and 0.3 deg need no more)."""

COARSE_TILT_STEP_DEG = 1.5
TILT_STEP_DEG = 0.25
"""Pitch steps of the plane search (deg): a coarse pass over the whole bound, then a fine one around the
coarse winner (at 4 m, 0.25 deg moves the floor by 1.7 cm, about half a height bin)."""

HEIGHT_BIN = 0.03
"""Height step of the plane search (m)."""

MIN_FLOOR_FRACTION = 0.04
"""A fitted floor holds at least this fraction of the sampled points ..."""

MIN_FLOOR_POINTS = 40
"""... and at least this many of them ..."""

MIN_FLOOR_SPAN = 0.6
"""... spread over at least this much (m) both along and across the view: a small patch is no floor."""

_TOLERANCE_BASE = 0.02
_TOLERANCE_QUADRATIC = 0.004
"""A point is on a plane within 0.02 m + 0.004 m * z^2 (Kinect depth steps grow with range squared)."""

REFINE_BANDS = (2.0, 1.0, 0.5)
"""The least-squares refinement takes the points within these multiples of the tolerance, narrowing: the
foot of a wall or of furniture, within the tolerance far away, would tip the plane."""

BELOW_WEIGHT = 3.0
"""Each point clearly below a candidate floor costs this many points on it: nothing is seen through a floor."""


@dataclass(frozen=True)
class Floor:
    """The floor in a camera's optical frame (x right, y down, z forward): a point p is ``height + up . p``
    above it. ``fitted`` says whether it came from the frame (else it is the mount's prior)."""

    up: tuple[float, float, float]
    height: float
    fitted: bool = False
    inliers: int = 0

    @classmethod
    def from_mount(cls, height: float, tilt: float, roll: float = 0.0) -> Floor:
        """The floor under a camera ``height`` above it, pitched ``tilt`` (rad, positive looking down) and
        rolled ``roll`` (rad, positive: the image's right side is lower)."""
        c, s = math.cos(tilt), math.sin(tilt)
        cr, sr = math.cos(roll), math.sin(roll)
        return cls((-sr * c, -cr * c, -s), float(height))

    @property
    def tilt(self) -> float:
        """Pitch of the camera over this floor (rad, positive looking down)."""
        return math.asin(max(-1.0, min(1.0, -self.up[2])))

    @property
    def roll(self) -> float:
        """Roll of the camera over this floor (rad, positive: the image's right side is lower)."""
        return math.atan2(-self.up[0], -self.up[1])

    def axes(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Unit vectors (optical frame) of the floor frame under the camera: forward, left and up (REP-103)."""
        ux, uy, uz = self.up
        fx, fy, fz = -uz * ux, -uz * uy, 1.0 - uz * uz  # the optical axis less its part along up
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if norm > 1e-9:
            fx, fy, fz = fx / norm, fy / norm, fz / norm
        else:  # looking straight down
            fx, fy, fz = 0.0, -1.0, 0.0
        left = (uy * fz - uz * fy, uz * fx - ux * fz, ux * fy - uy * fx)
        return np.array([fx, fy, fz]), np.array(left), np.array([ux, uy, uz])

    def as_json(self) -> dict[str, object]:
        """Plain data for reports (metres, degrees)."""
        return {
            "height_m": round(self.height, 3),
            "tilt_deg": round(math.degrees(self.tilt), 2),
            "roll_deg": round(math.degrees(self.roll), 2),
            "fitted": self.fitted,
            "inliers": self.inliers,
        }

    def describe(self) -> str:
        """One line for people."""
        how = f"fitted on {self.inliers} points" if self.fitted else "the mount's prior: no floor fitted"
        return f"camera {self.height:.2f} m above the floor, tilt {math.degrees(self.tilt):+.1f} deg, roll {math.degrees(self.roll):+.1f} deg ({how})"


def _tolerance(z: NDArray[np.floating]) -> NDArray[np.floating]:
    return _TOLERANCE_BASE + _TOLERANCE_QUADRATIC * z * z


_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


@lru_cache(maxsize=8)
def _golden_fractions(m: int) -> NDArray[np.float64]:
    """The fractional parts of 0, g, 2g, ... (m of them, g the golden ratio's conjugate), read-only."""
    out = np.modf(np.arange(m) * _GOLDEN)[0]
    out.flags.writeable = False
    return out


def spread(n: int, m: int) -> NDArray[np.intp]:
    """m of n indices (all n if n <= m) spread evenly and deterministically by a golden-ratio sequence: a
    fixed stride over points in raster order could keep a single image column."""
    if n <= m:
        return np.arange(n)
    return (_golden_fractions(m) * n).astype(np.intp)


def _vote(
    f: NDArray[np.float64], u: NDArray[np.float64], d: NDArray[np.float64], lo: float, n_bins: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Votes of the points (forward ``f``, up ``u`` in the prior's frame) for floors pitched by ``d`` from the
    prior and HEIGHT_BIN bins of camera height from ``lo``: (d, score, votes), each row one pitch."""
    hist = vote_histogram(f, u, np.sin(d), np.cos(d), lo, 1.0 / HEIGHT_BIN, n_bins).astype(float)
    beyond = hist[:, -1]
    hist = hist[:, 1:-1]
    votes = hist.copy()
    votes[:, 1:] += hist[:, :-1]
    votes[:, :-1] += hist[:, 1:]
    # Points more than two bins below each bin: the suffix sums of the histogram.
    suffix = np.cumsum(hist[:, ::-1], axis=1)[:, ::-1]
    below = np.zeros_like(hist)
    below[:, :-2] = suffix[:, 2:]
    below += beyond[:, None]
    return d, votes - BELOW_WEIGHT * below, votes


def fit_floor(points: NDArray[np.floating], prior: Floor, cfg: DetectorConfig, start: Floor | None = None) -> Floor:
    """The floor of a frame from its valid points ``points`` (N, 3, optical frame; REFINE_SIZE of them
    taken with :func:`spread` are enough), or ``prior`` when the floor is not in view well enough to fit.

    The search is a vote over (pitch, height) planes with the prior's roll: for each pitch every sampled
    point gives the camera's height above it, floor points pile up in one height bin, and the winner is
    the bin with the most points less ``BELOW_WEIGHT`` times the points below it. Least squares on the
    points near the winner then frees all three angles (roll included).

    ``start`` (the floor fitted to the previous frame of the same camera) skips the vote: the least squares
    start from it, and the result is kept if it is still a floor (enough points on it, few below it, within
    the prior's bounds); otherwise the full search runs.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < MIN_FLOOR_POINTS:
        return prior
    if start is not None and start.fitted:
        refined = _refine(pts, np.array(start.up), start.height, prior, cfg, check_below=True)
        if refined is not None:
            return refined
    max_tilt = math.radians(cfg.floor_max_tilt_error_deg)
    max_dh = float(cfg.floor_max_height_error)
    sample = pts[spread(len(pts), SAMPLE_SIZE)]
    n = len(sample)
    # Express the sample in the prior's roll-free frame: forward f, up u (u = prior.up); a pitch change
    # by d turns the up vector to cos(d) u - sin(d) f, so the camera's height above a point is -up.p.
    forward, _, up0 = prior.axes()
    f, u = sample @ forward, sample @ up0
    lo = prior.height - max_dh
    n_bins = int(math.ceil(2 * max_dh / HEIGHT_BIN)) + 1
    coarse = math.radians(COARSE_TILT_STEP_DEG)
    steps = int(max_tilt / coarse)
    d, score, votes = _vote(f, u, np.linspace(-steps, steps, 2 * steps + 1) * coarse, lo, n_bins)
    fine = math.radians(TILT_STEP_DEG)
    around = float(d[np.unravel_index(int(np.argmax(score)), score.shape)[0]])
    k = int(round(coarse / fine / 2))
    d = np.clip(around + np.arange(-k, k + 1) * fine, -max_tilt, max_tilt)
    d, score, votes = _vote(f, u, d, lo, n_bins)
    t_best, b_best = np.unravel_index(int(np.argmax(score)), score.shape)
    if votes[t_best, b_best] < max(MIN_FLOOR_POINTS, MIN_FLOOR_FRACTION * n):
        return prior
    dt = float(d[t_best])
    up = math.cos(dt) * up0 - math.sin(dt) * forward
    h = lo + (b_best + 0.5) * HEIGHT_BIN
    refined = _refine(pts, up, h, prior, cfg, check_below=False)
    return prior if refined is None else refined


def _refine(pts: NDArray[np.float64], up: NDArray[np.float64], h: float, prior: Floor, cfg: DetectorConfig, check_below: bool) -> Floor | None:
    """Weighted least squares from the plane (up, h), all angles free; None if the result is no floor
    within the prior's bounds (or, with ``check_below``, has too many points below it)."""
    up0 = np.array(prior.up)
    max_tilt = math.radians(cfg.floor_max_tilt_error_deg)
    p = np.ascontiguousarray(pts.T)  # (3, N): x, y, z rows
    tol = _tolerance(p[2])
    weight = 1.0 / (tol * tol)  # each point as sure as its depth: far points, noisier, count less
    for widen in REFINE_BANDS[-1:] if check_below else REFINE_BANDS:  # a start from the last frame is close
        near_up, near_h = up, h
        count, below, total, sums, products = plane_moments(p, tol, weight, *up, h, widen, 3.0)
        if count < max(MIN_FLOOR_POINTS, MIN_FLOOR_FRACTION * len(pts)):
            return None
        if check_below and BELOW_WEIGHT * below > count / 2:
            return None  # a table top or a step: the floor is below it
        centre = np.array(sums) / total
        xx, xy, xz, yy, yz, zz = products
        second = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]) / total
        _, vecs = np.linalg.eigh(second - np.outer(centre, centre))
        up = vecs[:, 0] * np.sign(vecs[:, 0] @ up0)
        h = -float(up @ centre)
    if float(up @ up0) < math.cos(max_tilt) or abs(h - prior.height) > cfg.floor_max_height_error or h <= 0:
        return None
    fitted = Floor((float(up[0]), float(up[1]), float(up[2])), h, True, count)
    fwd, left, _ = fitted.axes()
    along, across = plane_extent(p, tol, *near_up, near_h, widen, *fwd, *left)
    if along < MIN_FLOOR_SPAN or across < MIN_FLOOR_SPAN:
        return None
    return fitted
