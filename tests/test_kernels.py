"""The detector's compiled kernels against the plain array formulas they replace, on random images and points
with every kind of invalid depth (NaN, 0, negative, inf, beyond range)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import ndimage

from pfd.perception import kernels
from pfd.perception.person_shape import SHOULDER_STEP, UpperBody, judge

SPECIAL = [np.nan, 0.0, -1.0, np.inf, 4.55, 4.7, 9.0]


def _depth_image(seed: int, rows: int, cols: int, special: float) -> np.ndarray:
    """Noise over (0.3, 5) m, a smooth surface over the top half with a step down to it, and a ``special``
    share of invalid or out-of-range pixels."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 5.0, (rows, cols)).astype(np.float32)
    depth[: rows // 2] = np.float32(2.0) + rng.normal(0, 0.005, (rows // 2, cols)).astype(np.float32)
    holes = rng.random((rows, cols)) < special
    depth[holes] = rng.choice(np.array(SPECIAL, dtype=np.float32), size=int(holes.sum()))
    return depth


def _reference_cloud(depth: np.ndarray, rx: np.ndarray, ry: np.ndarray, lo: float, hi: float, jump: float, cut_jump: float):
    rows, cols = depth.shape
    with np.errstate(invalid="ignore"):
        valid = (depth > np.float32(lo)) & (depth <= np.float32(hi))
        limit = np.float32(jump) * depth
        fly = np.zeros(depth.shape, dtype=bool)
        step = np.abs(np.diff(depth, axis=1))
        fly[:, 1:-1] = (step[:, :-1] > limit[:, 1:-1]) & (step[:, 1:] > limit[:, 1:-1])
        step = np.abs(np.diff(depth, axis=0))
        fly[1:-1] |= (step[:-1] > limit[1:-1]) & (step[1:] > limit[1:-1])
        beyond = (depth > np.float32(hi)) & (depth <= np.float32(hi + cut_jump))
        cut = np.zeros(depth.shape, dtype=bool)
        for a, b, out in ((depth[:, 1:], depth[:, :-1], cut[:, 1:]), (depth[:, :-1], depth[:, 1:], cut[:, :-1]), (depth[1:], depth[:-1], cut[1:]), (depth[:-1], depth[1:], cut[:-1])):
            out |= (b > np.float32(hi)) & (np.abs(a - b) <= np.float32(cut_jump))
        cut &= depth >= np.float32(hi - cut_jump)
    flat = np.flatnonzero(valid & ~fly)
    z = depth.ravel()[flat]
    return flat, rx[flat % cols] * z, ry[flat // cols] * z, z, (cut.ravel()[flat] if beyond.any() else None)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 30), st.integers(1, 30), st.floats(0.0, 0.5))
def test_the_cloud_kernel_keeps_and_drops_the_pixels_the_array_formula_does(seed: int, rows: int, cols: int, special: float) -> None:
    depth = _depth_image(seed, rows, cols, special)
    rx = np.linspace(-0.7, 0.7, cols, dtype=np.float32)
    ry = np.linspace(-0.6, 0.6, rows, dtype=np.float32)
    flat, x, y, z, cut, sides, bottom = kernels.cloud_points(depth, rx, ry, 0.5, 4.5, 0.08, 0.15)
    ref = _reference_cloud(depth, rx, ry, 0.5, 4.5, 0.08, 0.15)
    for got, want in zip((flat, x, y, z), ref[:4]):
        np.testing.assert_array_equal(got, want)
    assert (cut is None) == (ref[4] is None)
    if cut is not None:
        np.testing.assert_array_equal(cut, ref[4])
    with np.errstate(invalid="ignore"):
        valid = (depth > 0.5) & (depth <= 4.5)
    if valid.any():
        columns, rows_ = np.flatnonzero(valid.any(axis=0)), np.flatnonzero(valid.any(axis=1))
        assert sides == (columns[0], columns[-1]) and bottom == rows_[-1]
    else:
        assert sides == (0, cols - 1) and bottom == rows - 1


def test_the_cloud_kernel_reads_a_strided_view_as_the_copy() -> None:
    depth = _depth_image(3, 40, 50, 0.2)
    view = depth[::2, ::2]
    rx, ry = np.linspace(-1, 1, view.shape[1], dtype=np.float32), np.linspace(-1, 1, view.shape[0], dtype=np.float32)
    a = kernels.cloud_points(view, rx, ry, 0.0, 4.5, 0.08, 0.15)
    b = kernels.cloud_points(np.ascontiguousarray(view), rx, ry, 0.0, 4.5, 0.08, 0.15)
    for x, y in zip(a[:4], b[:4]):
        np.testing.assert_array_equal(x, y)


_POINTS = hnp.arrays(np.float32, st.integers(0, 400), elements=st.floats(-6, 6, width=32))


@settings(max_examples=60, deadline=None)
@given(_POINTS, _POINTS, _POINTS, st.floats(0.5, 2.0), st.floats(-0.3, 0.3))
def test_the_ground_grid_bins_the_points_as_the_array_formula_does(x: np.ndarray, y: np.ndarray, z: np.ndarray, height: float, tilt: float) -> None:
    n = min(len(x), len(y), len(z))
    x, y, z = x[:n].copy(), y[:n].copy(), z[:n].copy()
    up = np.array([0.0, -math.cos(tilt), -math.sin(tilt)], dtype=np.float32)
    forward = np.array([0.0, -math.sin(tilt), math.cos(tilt)], dtype=np.float32)
    left = np.array([-1.0, 0.0, 0.0], dtype=np.float32)
    h32 = np.float32(height)
    got = kernels.ground_grid(x, y, z, h32, up, forward, left, 0.1, 2.3, 0.05)
    hh = h32 + up[0] * x + up[1] * y + up[2] * z
    f = forward[0] * x + forward[1] * y + forward[2] * z
    l = left[0] * x + left[1] * y + left[2] * z
    keep = np.flatnonzero((hh >= np.float32(0.1)) & (hh <= np.float32(2.3)) & (f > 0))
    if not len(keep):
        assert got is None
        return
    index, h, ff, ll, cell, grid, (x0, y0), hmax = got
    np.testing.assert_array_equal(index, keep)
    np.testing.assert_array_equal(h, hh[keep])
    np.testing.assert_array_equal(ff, f[keep])
    ix = np.floor(f[keep] / np.float32(0.05)).astype(np.intp)
    iy = np.floor(l[keep] / np.float32(0.05)).astype(np.intp)
    assert (x0, y0) == (ix.min(), iy.min()) and grid == (ix.max() - ix.min() + 1, iy.max() - iy.min() + 1)
    np.testing.assert_array_equal(cell, (ix - x0) * grid[1] + (iy - y0))
    want = np.full(grid[0] * grid[1], -np.inf, dtype=np.float32)
    np.maximum.at(want, cell, hh[keep])
    np.testing.assert_array_equal(hmax, want)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 300), elements=st.floats(-5, 5)), st.floats(0.5, 1.5), st.integers(1, 40))
def test_the_vote_histogram_counts_as_the_array_formula_does(f: np.ndarray, lo: float, n_bins: int) -> None:
    u = -np.abs(f[::-1]).copy()
    d = np.linspace(-0.2, 0.2, 7)
    got = kernels.vote_histogram(f, u, np.sin(d), np.cos(d), lo, 1 / 0.03, n_bins)
    heights = np.sin(d)[:, None] * f[None, :] - np.cos(d)[:, None] * u[None, :]
    b = ((heights - lo) * (1 / 0.03)).astype(np.intp)
    b[heights < lo] = -1
    b = np.minimum(b, n_bins) + 1
    want = np.stack([np.bincount(row, minlength=n_bins + 2) for row in b])
    np.testing.assert_array_equal(got, want)


def test_plane_moments_and_extent_match_their_array_formulas() -> None:
    rng = np.random.default_rng(5)
    p = np.ascontiguousarray(rng.uniform([-2, 0.9, 0.5], [2, 1.3, 4.5], (500, 3)).T)
    tol = 0.02 + 0.004 * p[2] ** 2
    weight = 1 / tol**2
    up = np.array([0.0, -1.0, 0.0])
    count, below, total, sums, products = kernels.plane_moments(p, tol, weight, *up, 1.1, 2.0, 3.0)
    above = 1.1 + up @ p
    near = np.abs(above) <= 2.0 * tol
    w = weight * near
    assert count == near.sum() and below == (above < -3.0 * tol).sum()
    np.testing.assert_allclose(total, w.sum(), rtol=1e-12)
    np.testing.assert_allclose(sums, p @ w, rtol=1e-12)
    second = (p * w) @ p.T
    np.testing.assert_allclose(products, second[np.triu_indices(3)], rtol=1e-12)
    along, across = kernels.plane_extent(p, tol, *up, 1.1, 2.0, 0, 0, 1, -1, 0, 0)
    assert along == np.ptp(p[2][near]) and across == np.ptp(-p[0][near])
    assert kernels.plane_extent(p, tol, *up, 50.0, 2.0, 0, 0, 1, -1, 0, 0) == (0.0, 0.0)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float32, st.integers(0, 300), elements=st.floats(0, 2.25, width=32)), st.integers(0, 2**31), st.booleans(), st.booleans(), st.floats(0, 1.0))
def test_the_shape_judge_gives_a_verdict_for_any_points(height: np.ndarray, seed: int, left: bool, right: bool, seen_above: float) -> None:
    rng = np.random.default_rng(seed)
    lateral = rng.normal(0, rng.uniform(0.01, 0.6), len(height)).astype(np.float32)
    radial = rng.normal(3, rng.uniform(0.0, 0.1), len(height)).astype(np.float32)
    verdict = judge(height, lateral, radial, left, right, seen_above)
    assert isinstance(verdict, (UpperBody, str)) and verdict
    assert verdict == judge(height, lateral, radial, left, right, seen_above)  # deterministic
    if isinstance(verdict, UpperBody):
        assert verdict.top <= float(height.max())
        if not (left or right):
            assert verdict.shoulder_width >= verdict.head_width + SHOULDER_STEP - 1e-9


def test_shape_rules_must_all_be_given() -> None:
    try:
        kernels.ShapeRules(head_band=0.1)
    except TypeError as e:
        assert "missing" in str(e)
    else:
        raise AssertionError("incomplete shape rules accepted")


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, max_side=25), elements=st.sampled_from([float(np.float32(v)) for v in (-np.inf, 0.5, 1.2, 1.5, 1.7, 1.75, 1.9, 2.5)])), st.integers(1, 4))
def test_local_peaks_are_the_cells_equal_to_scipys_maximum_filter(hmap: np.ndarray, radius: int) -> None:
    """scipy.ndimage.maximum_filter, mode "constant" with -inf beyond the edges, is the reference (its docs)."""
    local_max = ndimage.maximum_filter(hmap, size=2 * radius + 1, mode="constant", cval=-np.inf)
    want = np.nonzero((hmap == local_max) & (hmap >= np.float32(1.1)) & (hmap <= np.float32(2.3)))
    got = kernels.local_peaks(hmap, radius, 1.1, 2.3)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
