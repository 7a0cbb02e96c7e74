"""Depth-only person detection: fit the floor, grid the points on it, find heads, judge each by its shape.

1. Every stride-th pixel is back-projected without the flying pixels at depth edges
   (:mod:`pfd.perception.depth_points`), and the floor is fitted to the frame, starting from the
   mount's height and tilt (:mod:`pfd.perception.floor`).
2. Points between the floor and ceiling bands are binned on a ground-plane grid of ``cfg.cell``; the
   occupied cells joined by 8-connectivity are clusters, and each cell keeps the height of its highest point.
3. Heads are the local maxima of a cluster's height map of a person's height, at least HEAD_SEPARATION
   apart with a neck-and-shoulders dip of HEAD_DIP between them (as PCL's ground-based detector splits
   its clusters by heads): people standing together are one cluster with several heads.
4. Each head claims the cluster's points nearest to it, within half of ``cfg.max_person_width`` of its
   axis, higher points (arms out or raised) farther out and lower ones (hips and legs) closer in: a desk
   or a wall the person touches is not the person's. The upper body is then judged by :func:`pfd.perception.person_shape.judge`; heads that
   fail give their points to the others and those are judged again.
5. A person is placed at the median of their points on the floor (the middle of the body as seen, robust
   to arms and legs); one cut by a side of the image (head included, if a shoulder shows on the side in
   view) is kept with ``partial`` set, so the whole field of view serves; one whose head leaves the top
   of the image is left to :func:`pfd.perception.close_range.nearest_blob`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pfd.config import DetectorConfig
from pfd.core.readings import DepthFrame
from pfd.geometry import FloatArray
from pfd.perception.depth_points import Cloud, cloud, full_box
from pfd.perception.floor import REFINE_SIZE, Floor, fit_floor, spread
from pfd.perception.kernels import claim_points, ground_grid, local_peaks, person_points
from pfd.perception.person_shape import HEAD_BAND, UpperBody, judge, order_statistic

HEAD_SEPARATION = 0.3
"""Two heads of one cluster are at least this far apart on the floor (m)."""

PEAK_RADIUS = 0.15
"""A head is the highest point within this radius (m) of the height map: a tall neighbour's shoulder 0.3 m
away may be higher than a short person's head."""

HEAD_DIP = 0.15
"""Two height-map maxima are separate heads only if every path between them dips this much below the lower (m).

Without the dip a flat-topped wall or a torso would be cut into several "people"."""

ARM_DROP = 0.5
"""Points no lower than this below a head's top (m) are its person's out to ARM_REACH: arms out or raised."""

ARM_REACH = 0.9
"""How far from the head's axis (m) an arm is still the person's."""

HIP_FRACTION = 0.6
HIP_RADIUS = 0.3
"""Below HIP_FRACTION of the person's height (the elbows' and hands' height and lower: hips, legs) the
person's points are within HIP_RADIUS (m) of the axis: a desk or a chair beside them is not theirs."""

SIDE_MARGIN = 0.01
"""A cluster this close to a side edge of the view (fraction of the width) runs off it."""

BODY_HALF_DEPTH = 0.1
"""The body's axis lies this far (m) behind the middle of its visible surface, along the line of sight
(half an adult's chest depth)."""

NEAR_RADIUS = 0.45
"""A tracked target's body is looked for within this radius (m) of where it is expected."""

BODY_MIN_HEIGHT = 0.6
"""The points at a tracked target's place are a body only if they reach this high (m): a person sitting
or crouching does, a bag or a step does not."""

SURFACE_RING = 0.25
SURFACE_DEPTH = 0.15
SURFACE_EDGE = 0.05
"""A body stands free: the points at its place are a surface (a wall), not a body, when the same surface
is not seen to end on either side across the line of sight within SURFACE_RING (m): beyond their
outermost ones (those within SURFACE_EDGE, m, of the edge) there are points at the edge's distance along
the line of sight (within SURFACE_DEPTH, m), or nearer ones hiding what is there, and the surface is seen
to go on on one side at least. A wall reaches the top of the image as a tall person close by does, and
its points stand wherever the target is expected: taken for the target, it would carry a track along it
for as long as the wall goes on, while the person walks away behind a corner."""

SCORE_AREA = 0.25
"""Visible body area (m^2) whose worth of points gives a full point-count score ..."""

MIN_FILL = 0.6
"""... of which a person shows at least this fraction (a person half out of view or behind a desk shows
more): scraps of furniture and curtains far away are sparser."""

RANGE_CUT_FRACTION = 0.01
"""A candidate with this fraction of its points on a surface that runs on beyond ``cfg.max_range`` is cut
by the range limit (a person's outline against a farther background is a depth jump, not a run-on)."""

JUDGE_POINTS = 1500
"""The shape of a person is judged on at most this many of their points, spread over them all: a person
close by has ten times more, which tell nothing more about the shape and take ten times as long."""

MAX_ROUNDS = 3
"""Rounds of judging heads and handing the points of the failed ones to the others."""

_CLUSTER_STRUCTURE = np.ones((3, 3), dtype=bool)  # 8-connectivity on the ground grid


@dataclass(frozen=True, eq=False)
class PersonDetection:
    """A detected person.

    ``(x, y)`` is the middle of the visible body on the fitted floor, in the Kinect frame Fk (REP-103:
    x forward, y left): the median of the person's points, as a depth camera sees them and as people
    are annotated in depth captures; :attr:`centre` is the body's axis behind it. ``height`` is the top
    of the person above the floor, ``head`` the head's centroid in the camera optical frame, ``bbox`` the
    half-open image box (row0, col0, row1, col1) in full-resolution pixels. ``partial``: the body runs
    off a side of the image, so the position is less certain. ``shoulder_width``: across the line of sight.
    """

    x: float
    y: float
    height: float
    head: FloatArray
    n_points: int
    score: float
    bbox: tuple[int, int, int, int]
    partial: bool = False
    shoulder_width: float = math.nan

    @property
    def range(self) -> float:
        return math.hypot(self.x, self.y)

    @property
    def bearing(self) -> float:
        """Bearing in Fk (positive to the left)."""
        return math.atan2(self.y, self.x)

    @property
    def centre(self) -> tuple[float, float]:
        """Where the person stands (the body's axis on the floor, Fk): where the feet go, what to follow."""
        r = self.range
        if r <= 0:
            return self.x, self.y
        k = (r + BODY_HALF_DEPTH) / r
        return self.x * k, self.y * k

    def as_json(self) -> dict[str, object]:
        """Plain data for reports (metres)."""
        cx, cy = self.centre
        return {
            "x": round(self.x, 3),
            "y": round(self.y, 3),
            "centre": [round(cx, 3), round(cy, 3)],
            "height": round(self.height, 3),
            "partial": self.partial,
            "score": round(self.score, 3),
            "points": self.n_points,
            "bbox": list(self.bbox),
        }


@dataclass(frozen=True)
class Rejection:
    """A head candidate that was judged not to be a person: where (Fk, m), how high, and why."""

    x: float
    y: float
    top: float
    reason: str

    def as_json(self) -> dict[str, object]:
        return {"x": round(self.x, 3), "y": round(self.y, 3), "top": round(self.top, 3), "reason": self.reason}


@dataclass(frozen=True, eq=False)
class Detections:
    """What the detector found in one frame: the people, nearest first, the floor it measured them on, the
    head candidates it turned down (to explain a miss), and the body found at a tracked target's expected
    place when no person was (see :func:`detect`)."""

    people: list[PersonDetection]
    floor: Floor
    rejected: list[Rejection] = field(default_factory=list)
    near: tuple[float, float] | None = None
    near_reaches_top: bool = False  # the body at ``near`` runs off the top of the image: someone standing too close for their head


def detect(
    frame: DepthFrame, prior: Floor, cfg: DetectorConfig, near: tuple[float, float] | None = None, floor_hint: Floor | None = None
) -> Detections:
    """People in a depth frame, on the floor fitted to the frame.

    ``prior`` is the mount's floor (camera height and tilt), the bound of the fit and the floor used when
    the fit is off (``cfg.floor_fit``) or too little floor is in view. Invalid depth (NaN, 0, negative,
    inf) is ignored; the result may be empty.

    ``near`` is where a tracked target is expected (Fk, the body's axis). When no person is found within
    NEAR_RADIUS of it, the points standing there (a body of BODY_MIN_HEIGHT or more, within NEAR_RADIUS)
    are reported as :attr:`Detections.near`, the axis behind their middle: a person bending, sitting or
    too close for the head to be in view is not a person to the full-body tests, but is still there
    (:attr:`Detections.near_reaches_top`: the body runs off the top of the image, as a person standing
    too close does and a crouching one does not).

    ``floor_hint`` is the floor fitted to the previous frame of the same camera: the fit starts from it
    instead of searching (see :func:`pfd.perception.floor.fit_floor`).
    """
    points = cloud(frame, cfg.stride, cfg.max_range)
    if len(points.z) == 0:
        return Detections([], prior)
    floor = fit_floor(points.xyz(spread(len(points.z), REFINE_SIZE)), prior, cfg, floor_hint) if cfg.floor_fit else prior
    rejected: list[Rejection] = []
    people = _people(points, floor, cfg, np.shape(frame.depth_m), rejected)
    body, reaches_top = None, False
    if near is not None and all(math.dist(p.centre, near) > NEAR_RADIUS for p in people):
        found = _body_near(points, floor, near, cfg)
        if found is not None:
            body, reaches_top = found
    return Detections(people, floor, rejected, body, reaches_top)


def _body_near(points: Cloud, floor: Floor, near: tuple[float, float], cfg: DetectorConfig) -> tuple[tuple[float, float], bool] | None:
    """The axis of the body standing within NEAR_RADIUS of ``near`` (Fk) and whether it runs off the top of
    the image, or None when too little is there."""
    height = points.height(floor)
    forward, left = points.on_floor(floor)
    # Where the near surface of a body standing there would be: NEAR_RADIUS around the expected axis.
    there = ((forward - near[0]) ** 2 + (left - near[1]) ** 2 <= NEAR_RADIUS**2) & (height >= cfg.min_point_height) & (height <= cfg.max_point_height)
    min_points = max(1, int(math.ceil(cfg.min_points / points.sensor_stride**2)))
    if np.count_nonzero(there) < min_points:
        return None
    h = height[there]
    if float(h.max()) < BODY_MIN_HEIGHT:
        return None
    x, y = order_statistic(forward[there], 0.5), order_statistic(left[there], 0.5)
    r = math.hypot(x, y)
    if r > 0 and _surface_goes_on(forward, left, height, there, (x / r, y / r), min_points, cfg):
        return None
    k = (r + BODY_HALF_DEPTH) / r if r > 0 else 1.0
    reaches_top = bool(points.pixels[there].min() < points.shape[1])  # a point on the image's first row
    return (x * k, y * k), reaches_top


def _surface_goes_on(
    forward: NDArray[np.float32], left: NDArray[np.float32], height: NDArray[np.float32], there: NDArray[np.bool_], u: tuple[float, float], min_count: int, cfg: DetectorConfig
) -> bool:
    """Whether the points ``there`` (around a body's expected place, seen along the unit line of sight
    ``u``) are part of a surface that goes on past them (see SURFACE_RING): on neither side does it end in
    view. On a side, beyond their outermost ones in the image (by bearing, for the width SURFACE_RING
    makes at the edge's distance), it goes on where at least ``min_count`` points lie at the edge's
    distance (a wall seen at a slant goes on at a slant), and is hidden where as many lie nearer; on one
    side at least it must go on."""
    radial = u[0] * forward + u[1] * left
    bearing = np.arctan2(u[0] * left - u[1] * forward, radial)
    standing = (height >= cfg.min_point_height) & (height <= cfg.max_point_height) & ~there
    b, rad = bearing[there], radial[there]
    goes_on = False
    for edge, side in ((float(b.min()), -1.0), (float(b.max()), 1.0)):
        at_edge = float(np.median(rad[np.abs(b - edge) * rad <= SURFACE_EDGE]))
        off = side * (bearing - edge)
        band = standing & (off > 0) & (off <= SURFACE_RING / at_edge)
        on = np.count_nonzero(band & (np.abs(radial - at_edge) <= SURFACE_DEPTH)) >= min_count
        hidden = np.count_nonzero(band & (radial < at_edge - SURFACE_DEPTH)) >= min_count
        if not (on or hidden):
            return False  # the surface ends there: a body standing free on this side
        goes_on = goes_on or bool(on)
    return goes_on


def detect_people(frame: DepthFrame, camera_height: float, cfg: DetectorConfig, tilt: float = 0.0) -> list[PersonDetection]:
    """People in a depth frame, nearest first, for a camera ``camera_height`` above the floor (m) pitched
    ``tilt`` (rad, positive looking down): :func:`detect` with that prior."""
    return detect(frame, Floor.from_mount(camera_height, tilt), cfg).people


@dataclass(frozen=True)
class _Points:
    """The points kept for clustering (indices into the cloud) with their floor coordinates and grid cells."""

    index: NDArray[np.intp]
    height: NDArray[np.float32]
    forward: NDArray[np.float32]
    left: NDArray[np.float32]
    cell: NDArray[np.intp]  # flat index into the cropped ground grid
    grid: tuple[int, int]  # shape of the cropped grid
    origin: tuple[float, float]  # (forward, left) of the grid's corner
    hmax: NDArray[np.float32]  # per cell of the grid (flat): its highest point, -inf if empty


def _grid(points: Cloud, floor: Floor, cfg: DetectorConfig) -> _Points | None:
    """The points between the floor and ceiling bands and ahead of the camera, on a ground grid of ``cfg.cell``."""
    forward, left, up = (np.asarray(a, dtype=np.float32) for a in floor.axes())
    binned = ground_grid(points.x, points.y, points.z, np.float32(floor.height), up, forward, left, cfg.min_point_height, cfg.max_point_height, cfg.cell)
    if binned is None:
        return None
    index, h, f, l, cell, grid, (x0, y0), hmax = binned
    return _Points(index, h, f, l, cell, grid, (x0 * cfg.cell, y0 * cfg.cell), hmax)


def _people(points: Cloud, floor: Floor, cfg: DetectorConfig, shape: tuple[int, ...], rejected: list[Rejection]) -> list[PersonDetection]:
    kept = _grid(points, floor, cfg)
    if kept is None:
        return []
    hmax = kept.hmax
    hmap = hmax.reshape(kept.grid)
    labels, n_labels = ndimage.label(hmap > -np.inf, structure=_CLUSTER_STRUCTURE)
    lab = labels.ravel()
    # Clusters worth a look: a cell of a person's height, and enough points for one person.
    person_high = (hmax >= cfg.min_person_height) & (hmax <= cfg.max_person_height)
    hopeful = np.zeros(n_labels + 1, dtype=bool)
    hopeful[lab[person_high]] = True
    hopeful[0] = False
    point_label = lab[kept.cell]
    total = np.bincount(point_label, minlength=n_labels + 1)
    min_points = max(1, int(math.ceil(cfg.min_points / points.sensor_stride**2)))
    candidates = np.flatnonzero(hopeful & (total >= min_points))
    if len(candidates) == 0:
        return []
    radius = max(1, int(round(HEAD_SEPARATION / cfg.cell)))
    slices = ndimage.find_objects(labels)
    people: list[PersonDetection] = []
    for k in candidates.tolist():
        sl = slices[k - 1]
        inside = labels[sl] == k
        local = np.where(inside, hmap[sl], np.float32(-np.inf))
        # The local maxima within PEAK_RADIUS of a person's height, in raster order.
        pi, pj = local_peaks(local, max(1, int(round(PEAK_RADIUS / cfg.cell))), cfg.min_person_height, cfg.max_person_height)
        if len(pi) == 0:
            continue
        heads = _heads(local, pi, pj, radius)
        members = np.flatnonzero(point_label == k)
        people.extend(_judge_heads(points, kept, members, heads, (sl[0].start, sl[1].start), cfg, shape, min_points, rejected))
    people.sort(key=lambda p: p.range)
    return [p for p in people if p.range <= cfg.max_range]


def _heads(hmap: NDArray[np.float32], ci: NDArray[np.intp], cj: NDArray[np.intp], radius: int) -> list[tuple[int, int]]:
    """Grid cells of the separate heads among the peaks ``ci, cj`` of one cluster's height map, highest first.

    Candidates are at least HEAD_SEPARATION (``radius`` cells) apart; a lower candidate joins a higher one
    when both stay connected above (its height - HEAD_DIP), i.e. there is no neck-and-shoulders dip between.
    """
    order = np.argsort(-hmap[ci, cj], kind="stable")
    r2 = radius * radius
    peaks: list[tuple[int, int]] = []
    for i, j in zip(ci[order].tolist(), cj[order].tolist()):
        if all((i - pi) ** 2 + (j - pj) ** 2 >= r2 for pi, pj in peaks):
            peaks.append((i, j))
    heads = peaks[:1]
    for p in peaks[1:]:
        lab = ndimage.label(hmap >= float(hmap[p]) - HEAD_DIP, structure=_CLUSTER_STRUCTURE)[0]
        if all(lab[p] != lab[h] for h in heads):
            heads.append(p)
    return heads


def _judge_heads(
    points: Cloud,
    kept: _Points,
    members: NDArray[np.intp],
    heads: list[tuple[int, int]],
    corner: tuple[int, int],
    cfg: DetectorConfig,
    shape: tuple[int, ...],
    min_points: int,
    rejected: list[Rejection],
) -> list[PersonDetection]:
    """The people among one cluster's heads: each claims its points, is judged, and the failed give way."""
    cell = cfg.cell
    f, l, h = kept.forward[members], kept.left[members], kept.height[members]
    axes = np.array([[kept.origin[0] + (i + corner[0] + 0.5) * cell, kept.origin[1] + (j + corner[1] + 0.5) * cell] for i, j in heads])
    tops = np.full(len(heads), float(h.max()))  # refined per head below
    body_radius = cfg.max_person_width / 2
    alive = list(range(len(heads)))
    found: dict[int, PersonDetection] = {}
    for _ in range(MAX_ROUNDS):
        if not alive:
            break
        owner, top_of = claim_points(f, l, h, axes[alive, 0], axes[alive, 1], 2 * cell, ARM_DROP, ARM_REACH, body_radius, HIP_FRACTION, HIP_RADIUS)
        failed: dict[int, str] = {}
        found.clear()
        for m, k in enumerate(alive):
            top = float(top_of[m])  # the head's own cell and around it
            if not math.isfinite(top):
                failed[k] = "no points left"
                continue
            tops[k] = top
            sel = members[owner == m]
            if len(sel) < min_points:
                failed[k] = f"{len(sel)} points"
                continue
            person = _person(points, kept, sel, axes[k], top, cfg, shape)
            if isinstance(person, str):
                failed[k] = person
            else:
                found[k] = person
        if not failed:
            break
        rejected.extend(Rejection(float(axes[k, 0]), float(axes[k, 1]), float(tops[k]), why) for k, why in failed.items())
        alive = [k for k in alive if k not in failed]
    return list(found.values())


def _person(
    points: Cloud,
    kept: _Points,
    sel: NDArray[np.intp],
    axis: FloatArray,
    top: float,
    cfg: DetectorConfig,
    shape: tuple[int, ...],
) -> PersonDetection | str:
    """Judge the points ``sel`` (indices into the kept points) claimed by the head at ``axis``: the person,
    or why it is not one."""
    if not cfg.min_person_height <= top <= cfg.max_person_height:
        return f"{top:.2f} m tall"
    cols = points.shape[1]
    margin = int(round(SIDE_MARGIN * cols))
    dist = math.hypot(float(axis[0]), float(axis[1]))
    ux, uy = (float(axis[0]) / dist, float(axis[1]) / dist) if dist > 0 else (1.0, 0.0)
    # Without the points higher than the top (a neighbour's arm over this head); lateral: across the line of
    # sight, increasing to the left; a side's points: at the view's side edge (optical x grows to the
    # image's right, Fk's y to the left).
    m = person_points(
        sel, kept.index, kept.height, kept.forward, kept.left, points.pixels, cols, points.range_cut, top, HEAD_BAND,
        points.sides[0] + margin, points.sides[1] - margin, points.bottom - 1, ux, uy, points.x, points.y, points.z,
    )
    if m is None or m["head"] is None:
        return "no points left"
    if m["top_row"] == 0:
        return "cut by the top of the image"  # its height is unknown
    n = m["n"]
    if m["cut"] >= RANGE_CUT_FRACTION * n:
        return "runs beyond the range limit"  # its shape in range is a cut, not its own
    h, seen_above = m["height"], m["seen_above"]
    sub = spread(n, JUDGE_POINTS)
    if len(sub) < n:  # the shape needs no more points; keep the top among them
        sub = np.append(sub, m["highest"])
    body = judge(h[sub], m["lateral"][sub], m["radial"][sub], cut_left=m["at_left"], cut_right=m["at_right"], seen_above=seen_above)
    if not isinstance(body, UpperBody):
        return body
    centroid = np.array(m["head"], dtype=np.float64)
    x, y = m["median"]
    rng = max(float(np.linalg.norm(centroid)), 1e-3)
    expected = SCORE_AREA * points.rays.focal_area / rng**2
    fill = min(1.0, n / max(expected, 1.0))
    partial = bool(m["at_left"] or m["at_right"])
    if fill < MIN_FILL and not partial and seen_above == 0.0:  # a body cut by the image shows less
        return f"{n} points: too few for a person {rng:.1f} m away"
    return PersonDetection(
        x=x,
        y=y,
        height=top,
        head=centroid,
        n_points=n,
        score=float(fill * (0.5 if partial else 1.0)),
        bbox=full_box(m["box"], points.stride, shape),
        partial=partial,
        shoulder_width=body.shoulder_width,
    )
