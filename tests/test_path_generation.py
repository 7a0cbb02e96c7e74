"""Path generation (section III-D): position filter, moving average, B-spline resampling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline
from scipy.spatial import cKDTree

from pfd.config import PathConfig
from pfd.control.path_generation import (
    BSplineResampler,
    CentredMovingAverage,
    PathGenerator,
    STANDING_S,
    PositionFilter,
    bspline_segment,
)
from pfd.errors import ConfigError
from pfd.geometry import distances_to_polyline

CFG = PathConfig()


def walk(n: int, dt: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """A smooth walk at about 1 m/s that every filter rule accepts (25 cm steps, gentle curvature)."""
    t = np.arange(n) * dt
    x = 1.0 * t
    y = 0.8 * np.sin(0.5 * x)
    return t, np.column_stack([x, y])


def smoothed(points: np.ndarray, span: int) -> np.ndarray:
    """Batch centred moving average with the start window shrunk symmetrically (the reference)."""
    h = span // 2
    out = []
    for i in range(len(points) - h):
        k = min(i, h)
        out.append(points[i - k : i + k + 1].mean(axis=0))
    return np.array(out)


def reference_spline(control: np.ndarray) -> tuple[BSpline, float, float]:
    """scipy's uniform cubic B-spline on the start-clamped control polygon, with its parameter domain."""
    padded = np.vstack([control[:1], control[:1], control])
    knots = np.arange(len(padded) + 4, dtype=float)
    return BSpline(knots, padded, 3), 3.0, float(len(padded))


def test_segment_matches_scipy_bspline() -> None:
    rng = np.random.default_rng(1)
    control = rng.normal(size=(9, 2))
    knots = np.arange(len(control) + 4, dtype=float)
    spline = BSpline(knots, control, 3)
    u = np.linspace(0.0, 1.0, 201)
    for j in range(len(control) - 3):
        np.testing.assert_allclose(bspline_segment(control[j : j + 4], u), spline(3.0 + j + u), atol=1e-9, rtol=0)


def test_path_starts_at_first_observation_and_lies_on_the_spline() -> None:
    t, pts = walk(40)
    gen = PathGenerator(CFG)
    for ti, p in zip(t, pts):
        gen.add(ti, p)
    assert gen.counts.accepted == len(pts)
    path = gen.path
    np.testing.assert_allclose(path[0], pts[0], atol=1e-12)
    spline, lo, hi = reference_spline(smoothed(pts, CFG.smoothing_span))
    dense = spline(np.linspace(lo, hi, 200_001))
    _, nearest = cKDTree(dense).query(path)
    off_curve = [
        distances_to_polyline(p[None, :], dense[max(0, i - 2) : i + 3])[0] for p, i in zip(path, nearest)
    ]
    assert max(off_curve) < 1e-6


def test_spacing_is_uniform_within_and_across_calls() -> None:
    t, pts = walk(60)
    gen = PathGenerator(CFG)
    for ti, p in zip(t, pts):
        gen.add(ti, p)
    gaps = np.hypot(*np.diff(gen.path, axis=0).T)
    assert len(gaps) > 500
    assert np.abs(gaps - CFG.spacing).max() < 1e-3
    assert np.abs(gaps - CFG.spacing).max() < 1e-5  # in fact far tighter than required


def test_incremental_output_equals_batch_resampling() -> None:
    t, pts = walk(50)
    gen = PathGenerator(CFG)
    pieces = [gen.add(ti, p) for ti, p in zip(t, pts)]
    incremental = np.vstack(pieces)
    np.testing.assert_array_equal(incremental, gen.path)

    # Batch: the whole curve at once, arc length from a very dense sampling, points every `spacing`.
    spline, lo, hi = reference_spline(smoothed(pts, CFG.smoothing_span))
    dense = spline(np.linspace(lo, hi, 400_001))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    targets = np.arange(0.0, s[-1], CFG.spacing)
    batch = np.column_stack([np.interp(targets, s, dense[:, 0]), np.interp(targets, s, dense[:, 1])])
    n = min(len(batch), len(incremental))
    assert abs(len(batch) - len(incremental)) <= 1
    np.testing.assert_allclose(incremental[:n], batch[:n], atol=2e-5, rtol=0)


def test_output_does_not_depend_on_how_observations_are_split() -> None:
    """Feeding the same stream to two generators, one reset midway and replayed, gives the same path."""
    t, pts = walk(30)
    a, b = PathGenerator(CFG), PathGenerator(CFG)
    for ti, p in zip(t, pts):
        a.add(ti, p)
    for ti, p in zip(t[:10], pts[:10]):
        b.add(ti, p)
    b.reset()
    assert len(b.path) == 0
    for ti, p in zip(t, pts):
        b.add(ti, p)
    np.testing.assert_array_equal(a.path, b.path)


def test_noisy_walk_gives_a_smooth_path_near_the_true_one() -> None:
    rng = np.random.default_rng(7)
    dt = 1.0 / 30.0
    t = np.arange(0.0, 12.0, dt)
    truth = np.column_stack([1.0 * t, 1.5 * np.sin(0.3 * t)])
    noisy = truth + rng.normal(scale=0.04, size=truth.shape)
    gen = PathGenerator(CFG)
    for ti, p in zip(t, noisy):
        gen.add(ti, p)
    path = gen.path
    assert len(path) > 400
    assert distances_to_polyline(path, truth).max() < 0.12
    assert np.abs(np.hypot(*np.diff(path, axis=0).T) - CFG.spacing).max() < 1e-3


# --- Position filter ----------------------------------------------------------------------


def feed(flt: PositionFilter, seq: list[tuple[float, tuple[float, float]]]) -> list[bool]:
    return [flt.accept(t, np.array(p, dtype=float)) for t, p in seq]


def test_jitter_rule_measures_from_the_last_accepted_point() -> None:
    flt = PositionFilter(CFG)
    # 4 cm steps: each is within 15 cm of the previous observation, but the drift leaves the radius.
    seq = [(0.1 * i, (0.04 * i, 0.0)) for i in range(9)]
    assert feed(flt, seq) == [True, False, False, False, True, False, False, False, True]
    assert flt.counts.jitter == 6
    assert flt.counts.accepted == 3


def test_jitter_rule_boundary_is_inclusive() -> None:
    flt = PositionFilter(CFG)
    assert feed(flt, [(0.0, (0.0, 0.0)), (1.0, (0.15, 0.0)), (2.0, (0.1501, 0.1))]) == [True, False, True]


def test_speed_rule_rejects_an_outlier_and_keeps_the_reference() -> None:
    flt = PositionFilter(CFG)
    seq = [(0.0, (0.0, 0.0)), (0.2, (0.2, 0.0)), (0.25, (2.0, 1.0)), (0.4, (0.4, 0.0))]
    assert feed(flt, seq) == [True, True, False, True]
    assert flt.counts.speed == 1


def test_speed_rule_uses_elapsed_time_so_a_move_after_a_long_loss_passes() -> None:
    flt = PositionFilter(CFG)
    # 3 m in 0.5 s is 6 m/s; 3 m in 2.5 s is 1.2 m/s.
    assert feed(flt, [(0.0, (0.0, 0.0)), (0.5, (3.0, 0.0))]) == [True, False]
    assert feed(flt, [(2.5, (3.0, 0.0))]) == [True]


def test_acceleration_rule() -> None:
    flt = PositionFilter(CFG)
    # Walking +x at 1 m/s, then a point implying 1.385 m/s in -y (under the speed limit):
    # |dv| = 1.708 m/s between interval midpoints 0.165 s apart is 10.4 m/s^2 > 1 g.
    seq = [(0.0, (0.0, 0.0)), (0.2, (0.2, 0.0)), (0.33, (0.2, -0.18))]
    assert feed(flt, seq) == [True, True, False]
    assert flt.counts.accel == 1
    assert flt.counts.speed == 0
    # A similar turn over a longer time is plausible: |dv| = 1.25 m/s over 0.3 s is 4.2 m/s^2.
    flt.reset()
    assert feed(flt, [(0.0, (0.0, 0.0)), (0.2, (0.2, 0.0)), (0.6, (0.2, -0.3))]) == [True, True, True]


def test_acceleration_rule_needs_two_accepted_points() -> None:
    flt = PositionFilter(CFG)
    assert feed(flt, [(0.0, (0.0, 0.0)), (0.11, (0.16, 0.0))]) == [True, True]
    assert flt.counts.accel == 0


def test_stale_and_invalid_observations() -> None:
    flt = PositionFilter(CFG)
    assert feed(flt, [(1.0, (0.0, 0.0)), (1.0, (1.0, 0.0)), (0.5, (1.0, 0.0)), (2.0, (np.nan, 0.0))]) == [
        True,
        False,
        False,
        False,
    ]
    assert flt.accept(float("nan"), np.array([1.0, 0.0])) is False
    assert flt.counts.stale == 2
    assert flt.counts.invalid == 2


def test_a_bad_first_point_does_not_lock_the_filter() -> None:
    flt = PositionFilter(CFG)
    assert flt.accept(0.0, np.array([5.0, 5.0]))  # an outlier becomes the first reference
    dt = 1.0 / 30.0
    results = [flt.accept(0.1 + k * dt, np.array([0.04 * k, 0.0])) for k in range(20)]
    n = CFG.reseed_after
    assert results[: n - 1] == [False] * (n - 1)
    assert results[n - 1] is True  # the n-th consistent rejection re-seeds the filter
    assert flt.counts.reseeds == 1
    assert flt.counts.speed == n - 1
    # From there on the walk is filtered normally (jitter against the new reference).
    assert flt.counts.jitter > 0 and any(results[n:])


def test_scattered_outliers_never_reseed() -> None:
    flt = PositionFilter(CFG)
    flt.accept(0.0, np.array([0.0, 0.0]))
    rng = np.random.default_rng(3)
    dt = 1.0 / 30.0
    for k in range(1, 60):
        # Outliers scattered metres apart every frame: each is inconsistent with the previous one.
        assert not flt.accept(k * dt, rng.uniform(-10.0, 10.0, size=2) + np.array([20.0, 0.0]) * (k % 2))
    assert flt.counts.reseeds == 0


# --- Moving average and resampler ------------------------------------------------------------


def test_centred_moving_average_with_shrunk_start() -> None:
    ma = CentredMovingAverage(5)
    xs = [0.0, 1.0, 2.0, 10.0, 4.0, 5.0, 6.0]
    out = [ma.push(np.array([x, 0.0])) for x in xs]
    assert out[0] is not None and out[0][0] == 0.0
    assert out[1] is None
    assert out[2] is not None and out[2][0] == pytest.approx(1.0)  # point 1 over points 0..2
    assert out[3] is None
    assert out[4] is not None and out[4][0] == pytest.approx(17.0 / 5.0)  # point 2 over 0..4
    assert out[5] is not None and out[5][0] == pytest.approx(22.0 / 5.0)  # point 3 over 1..5
    assert out[6] is not None and out[6][0] == pytest.approx(27.0 / 5.0)  # point 4 over 2..6


def test_span_one_passes_points_through_and_even_span_is_refused() -> None:
    ma = CentredMovingAverage(1)
    assert ma.push(np.array([3.0, 4.0])).tolist() == [3.0, 4.0]
    with pytest.raises(ConfigError, match="smoothing_span"):
        CentredMovingAverage(4)


def test_resampler_starts_on_the_first_control_point_and_follows_a_straight_line() -> None:
    rs = BSplineResampler(0.02)
    first = rs.push(np.array([1.0, 2.0]))
    np.testing.assert_array_equal(first, [[1.0, 2.0]])
    out = [first] + [rs.push(np.array([1.0 + 0.3 * k, 2.0])) for k in range(1, 6)]
    pts = np.vstack(out)
    np.testing.assert_allclose(pts[:, 1], 2.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(pts[:, 0]), 0.02, atol=1e-5)


def test_the_path_is_completed_to_where_a_person_stopped() -> None:
    """Walking 30 Hz observations, then standing: after STANDING_S the path runs on to the standing
    point (it trails by the smoothing and the spline until then), and on when they walk on."""
    gen = PathGenerator(CFG)
    dt, t = 1.0 / 30.0, 0.0
    for k in range(90):  # 3 s at 0.8 m/s along x
        gen.add(t, [0.8 * t, 0.0])
        t += dt
    stop = np.array([0.8 * (t - dt), 0.0])
    trailing = float(stop[0] - gen.path[-1, 0])
    assert trailing > 0.3  # the moving average and the spline hold the newest points back
    for _ in range(int((STANDING_S - 0.25) / dt)):  # standing, within the jitter radius: nothing yet
        assert not len(gen.add(t, stop + [0.01, 0.0]))
        t += dt
    for _ in range(10):
        gen.add(t, stop + [0.01, 0.0])
        t += dt
    path = gen.path
    assert np.hypot(*(path[-1] - stop)) < CFG.jitter_radius + 1e-9  # ends where they stand
    assert np.all(np.diff(path[:, 0]) > 0) and np.abs(path[:, 1]).max() < 1e-9  # straight on, no loop back
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert steps.max() <= CFG.spacing * 1.001  # evenly spaced as the rest of the path (the arc length inversion is to 1e-4)
    ended = len(path)
    for _ in range(30):  # stands on: the path stays ended
        gen.add(t, stop)
        t += dt
    assert len(gen.path) == ended
    for k in range(60):  # walks on
        gen.add(t, stop + [0.8 * (k + 1) * dt, 0.0])
        t += dt
    assert gen.path[-1, 0] > stop[0] + 0.5 and np.all(np.diff(gen.path[:, 0]) > -1e-9)


def test_a_walking_person_never_ends_the_path() -> None:
    gen = PathGenerator(CFG)
    dt = 1.0 / 30.0
    for k in range(300):  # 10 s at 0.2 m/s: slow, but walking
        gen.add(k * dt, [0.2 * k * dt, 0.0])
    assert not gen._ended
    assert gen.path[-1, 0] < 0.2 * 10.0 - 0.2  # still trailing the newest observations
