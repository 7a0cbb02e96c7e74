# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The person detector's inner loops, compiled: one pass over the pixels or points where numpy would make a
dozen, each a full array. At 30 frames a second the detector's cost was numpy's per-call overhead, not its
arithmetic (see benchmarks/bench_pfd.py).

Pure functions of arrays, no state. Single precision where the detector works in single precision, with
the same order of operations as the array expressions they replace (built with -ffp-contract=off, so no
fused multiply-adds change the rounding between machines).
"""

import numpy as np

from libc.math cimport fabsf, fabs, INFINITY

ctypedef Py_ssize_t intp


cdef inline intp floor_int(double q) noexcept:
    """floor(q) as an integer, for finite q within the integer's range: a cast and a correction, not a call
    to libm's floor (which is not inlined on baseline x86-64)."""
    cdef intp i = <intp>q
    return i - 1 if q < i else i


def cloud_points(const float[:, :] depth, const float[:] ray_x, const float[:] ray_y, double min_range, double max_range,
                 double jump, double cut_jump):
    """The usable pixels of a subsampled depth image (see :func:`pfd.perception.depth_points.cloud`).

    A pixel is valid when min_range < depth <= max_range; it is dropped as a flying pixel when its depth
    differs by more than ``jump`` times its own from both neighbours along its row, or along its column.
    Returns (flat indices, x, y, z, range_cut or None, (first, last) column with a valid pixel, last row
    with one). ``range_cut`` marks each kept pixel next (4-neighbour) to one of the same surface within
    ``cut_jump`` beyond max_range; it is None when no pixel of the image lies in that band.
    """
    cdef intp rows = depth.shape[0], cols = depth.shape[1]
    cdef float lo = <float>min_range, hi = <float>max_range, fjump = <float>jump
    cdef float band_hi = <float>(max_range + cut_jump), near_lo = <float>(max_range - cut_jump), fcut = <float>cut_jump
    cdef intp r, c, n = 0, first_col = cols, last_col = -1, last_row = -1
    cdef float d, limit, q
    cdef bint any_beyond = False, flying, cut
    flat_a = np.empty(rows * cols, dtype=np.intp)
    x_a = np.empty(rows * cols, dtype=np.float32)
    y_a = np.empty(rows * cols, dtype=np.float32)
    z_a = np.empty(rows * cols, dtype=np.float32)
    cut_a = np.empty(rows * cols, dtype=np.bool_)
    cdef intp[:] flat = flat_a
    cdef float[:] xs = x_a, ys = y_a, zs = z_a
    cdef unsigned char[:] cuts = cut_a.view(np.uint8)
    for r in range(rows):
        for c in range(cols):
            d = depth[r, c]
            if not (d > lo and d <= hi):
                if d > hi and d <= band_hi:
                    any_beyond = True
                continue
            if c < first_col:
                first_col = c
            if c > last_col:
                last_col = c
            last_row = r
            limit = fjump * d
            flying = False
            if 0 < c < cols - 1:
                flying = fabsf(d - depth[r, c - 1]) > limit and fabsf(depth[r, c + 1] - d) > limit
            if not flying and 0 < r < rows - 1:
                flying = fabsf(d - depth[r - 1, c]) > limit and fabsf(depth[r + 1, c] - d) > limit
            if flying:
                continue
            cuts[n] = False
            if d >= near_lo:  # kept only if some pixel of the image is just beyond the range (see below)
                cut = False
                if c > 0:
                    q = depth[r, c - 1]
                    cut = q > hi and fabsf(d - q) <= fcut
                if not cut and c < cols - 1:
                    q = depth[r, c + 1]
                    cut = q > hi and fabsf(d - q) <= fcut
                if not cut and r > 0:
                    q = depth[r - 1, c]
                    cut = q > hi and fabsf(d - q) <= fcut
                if not cut and r < rows - 1:
                    q = depth[r + 1, c]
                    cut = q > hi and fabsf(d - q) <= fcut
                cuts[n] = cut
            flat[n] = r * cols + c
            zs[n] = d
            xs[n] = ray_x[c] * d
            ys[n] = ray_y[r] * d
            n += 1
    if last_col < 0:  # no valid pixel: the whole image
        first_col, last_col, last_row = 0, cols - 1, rows - 1
    sides = (first_col, last_col)
    bottom = last_row
    return flat_a[:n], x_a[:n], y_a[:n], z_a[:n], (cut_a[:n] if any_beyond else None), sides, bottom


def ground_grid(const float[:] x, const float[:] y, const float[:] z, float height, const float[:] up, const float[:] forward,
                const float[:] left, double min_height, double max_height, double cell):
    """The points between ``min_height`` and ``max_height`` above a floor and ahead of the camera, binned on
    a ground grid of ``cell`` (see :func:`pfd.perception.detector._grid`).

    ``height + up . p`` is a point's height, ``forward . p`` and ``left . p`` its floor coordinates. Returns
    None when no point is kept, else (index into the points, height, forward, left, flat cell index, grid
    shape, grid origin in cells, highest point per cell or -inf).
    """
    cdef intp n = x.shape[0], i, k = 0, ix, iy
    cdef float h, f, l, lo = <float>min_height, hi = <float>max_height, fcell = <float>cell
    cdef float ux = up[0], uy = up[1], uz = up[2], fx = forward[0], fy = forward[1], fz = forward[2]
    cdef float lx = left[0], ly = left[1], lz = left[2]
    cdef intp x0 = 0, y0 = 0, x1 = 0, y1 = 0
    index_a = np.empty(n, dtype=np.intp)
    h_a = np.empty(n, dtype=np.float32)
    f_a = np.empty(n, dtype=np.float32)
    l_a = np.empty(n, dtype=np.float32)
    bins_a = np.empty((2, n), dtype=np.intp)
    cdef intp[:] index = index_a
    cdef intp[:, :] bins = bins_a
    cdef float[:] hs = h_a, fs = f_a, ls = l_a
    for i in range(n):
        h = height + ux * x[i] + uy * y[i] + uz * z[i]
        if not (h >= lo and h <= hi):
            continue
        f = fx * x[i] + fy * y[i] + fz * z[i]
        if not f > 0:
            continue
        l = lx * x[i] + ly * y[i] + lz * z[i]
        ix = floor_int(f / fcell)
        iy = floor_int(l / fcell)
        if k == 0:
            x0 = x1 = ix
            y0 = y1 = iy
        else:
            x0, x1 = min(x0, ix), max(x1, ix)
            y0, y1 = min(y0, iy), max(y1, iy)
        index[k] = i
        hs[k] = h
        fs[k] = f
        ls[k] = l
        bins[0, k] = ix
        bins[1, k] = iy
        k += 1
    if k == 0:
        return None
    cdef intp gx = x1 - x0 + 1, gy = y1 - y0 + 1
    cell_a = np.empty(k, dtype=np.intp)
    hmax_a = np.full(gx * gy, -np.inf, dtype=np.float32)
    cdef intp[:] cells = cell_a
    cdef float[:] hmax = hmax_a
    cdef intp j
    for i in range(k):
        j = (bins[0, i] - x0) * gy + (bins[1, i] - y0)
        cells[i] = j
        if hs[i] > hmax[j]:
            hmax[j] = hs[i]
    return index_a[:k], h_a[:k], f_a[:k], l_a[:k], cell_a, (gx, gy), (x0, y0), hmax_a


def vote_histogram(const double[:] f, const double[:] u, const double[:] sin_d, const double[:] cos_d, double lo,
                   double inv_bin, intp n_bins):
    """Per pitch t, the histogram over ``n_bins`` height bins from ``lo`` of the camera heights
    sin_d[t] f - cos_d[t] u of the points, with bin 0 for heights above every bin (below ``lo``) and bin
    n_bins + 1 for those below every bin: (T, n_bins + 2) counts (see :func:`pfd.perception.floor._vote`)."""
    cdef intp T = sin_d.shape[0], n = f.shape[0], t, i, b
    cdef double h
    hist_a = np.zeros((T, n_bins + 2), dtype=np.intp)
    cdef intp[:, :] hist = hist_a
    for t in range(T):
        for i in range(n):
            h = sin_d[t] * f[i] - cos_d[t] * u[i]
            if h < lo:
                b = -1
            else:
                b = <intp>((h - lo) * inv_bin)
                if b > n_bins:
                    b = n_bins
            hist[t, b + 1] += 1
    return hist_a


def plane_moments(const double[:, :] p, const double[:] tol, const double[:] weight, double ux, double uy, double uz,
                  double h, double band, double below_band):
    """The points (rows x, y, z of ``p``) within ``band`` times their tolerance of the plane h + up . p = 0:
    (their count, the count more than ``below_band`` tolerances below it, and their weighted moments: total
    weight, the three weighted sums and the six weighted products xx, xy, xz, yy, yz, zz)."""
    cdef intp n = p.shape[1], i, count = 0, below = 0
    cdef double a, w, px, py, pz, t
    cdef double sw = 0, sx = 0, sy = 0, sz = 0, sxx = 0, sxy = 0, sxz = 0, syy = 0, syz = 0, szz = 0
    for i in range(n):
        px, py, pz = p[0, i], p[1, i], p[2, i]
        a = h + (ux * px + uy * py + uz * pz)
        t = tol[i]
        if a < -below_band * t:
            below += 1
        if fabs(a) > band * t:
            continue
        count += 1
        w = weight[i]
        sw += w
        sx += w * px
        sy += w * py
        sz += w * pz
        sxx += w * px * px
        sxy += w * px * py
        sxz += w * px * pz
        syy += w * py * py
        syz += w * py * pz
        szz += w * pz * pz
    return count, below, sw, (sx, sy, sz), (sxx, sxy, sxz, syy, syz, szz)


def plane_extent(const double[:, :] p, const double[:] tol, double ux, double uy, double uz, double h, double band,
                 double ax, double ay, double az, double bx, double by, double bz):
    """The spans along the directions a and b of the points within ``band`` tolerances of the plane
    h + up . p = 0 (0 when none is)."""
    cdef intp n = p.shape[1], i
    cdef double px, py, pz, s, a_lo = INFINITY, a_hi = -INFINITY, b_lo = INFINITY, b_hi = -INFINITY
    for i in range(n):
        px, py, pz = p[0, i], p[1, i], p[2, i]
        if fabs(h + (ux * px + uy * py + uz * pz)) > band * tol[i]:
            continue
        s = ax * px + ay * py + az * pz
        a_lo, a_hi = min(a_lo, s), max(a_hi, s)
        s = bx * px + by * py + bz * pz
        b_lo, b_hi = min(b_lo, s), max(b_hi, s)
    if a_hi < a_lo:
        return 0.0, 0.0
    return a_hi - a_lo, b_hi - b_lo


# --- The shape of a person (see pfd.perception.person_shape, which owns the rules and the reasons) ---------

from libc.math cimport sqrt, rint
from libc.stdlib cimport labs

SHAPE_OK = 0
HEAD_TOO_WIDE = 1
HEAD_TOO_NARROW = 2
NO_SHOULDERS = 3
SHOULDERS_TOO_NARROW = 4
NO_RIGHT_SHOULDER = 5
NO_LEFT_SHOULDER = 6
SHOULDERS_NOT_WIDER = 7
UPPER_FAILURES = 7
"""Codes up to this one are found at the head or the shoulders: perhaps only a raised arm's."""
TORSO_SPARSE = 8
HEAD_BESIDE_TORSO = 9
POLE_LEGS = 10
FLAT_FACE = 11


cdef class ShapeRules:
    """The thresholds of the shape tests, set once by keyword (every one of them) from their documented
    constants."""

    cdef public double head_band, min_head_width, max_head_width, shoulder_top, shoulder_bottom, shoulder_step
    cdef public double min_shoulder_width, torso_low, torso_high, torso_bin, torso_fill, max_head_offset
    cdef public double leg_low, leg_high, leg_min_span, min_leg_width, run_bin, flat_band_low, flat_bin
    cdef public double flat_rms, flat_min_size
    cdef public int leg_min_points, run_gap, flat_min_bins, flat_min_points

    def __init__(self, **rules):
        names = {"head_band", "min_head_width", "max_head_width", "shoulder_top", "shoulder_bottom", "shoulder_step",
                 "min_shoulder_width", "torso_low", "torso_high", "torso_bin", "torso_fill", "max_head_offset",
                 "leg_low", "leg_high", "leg_min_span", "min_leg_width", "run_bin", "flat_band_low", "flat_bin",
                 "flat_rms", "flat_min_size", "leg_min_points", "run_gap", "flat_min_bins", "flat_min_points"}
        if set(rules) != names:
            raise TypeError(f"shape rules: missing {sorted(names - set(rules))}, unknown {sorted(set(rules) - names)}")
        for name, value in rules.items():
            setattr(self, name, value)


cdef double kth(double* a, intp n, intp k) noexcept:
    """The k-th smallest of a[0:n] (a is reordered): Hoare's selection."""
    cdef intp lo = 0, hi = n - 1, i, j
    cdef double pivot, t
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]; a[i] = a[j]; a[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


cdef double quantile(double* a, intp n, double q) noexcept:
    """The value at fraction q of the sorted a[0:n] (n > 0), no interpolation, as order_statistic."""
    cdef intp k = <intp>(q * (n - 1) + 0.5)
    if k > n - 1:
        k = n - 1
    if k < 0:
        k = 0
    return kth(a, n, k)


cdef void run_of(double* a, intp n, double run_bin, int run_gap, bint most, double centre, double* lo, double* hi,
                 intp* counts) noexcept:
    """The run of ``run_bin`` bins of a[0:n] (n > 0; gaps of up to ``run_gap`` empty bins bridged) holding most
    points (``most``) or holding ``centre`` (else the run nearest to it): its points' lowest and highest in
    lo, hi. ``counts`` holds a count per bin over the span of a."""
    cdef intp i, b, lo_bin = 0, n_bins, first, last, run_first, run_last, run_points, best_first = 0, best_last = 0
    cdef intp best_key = -1, key, c = 0, points
    cdef double x
    for i in range(n):
        b = floor_int(a[i] / run_bin)
        if i == 0 or b < lo_bin:
            lo_bin = b
    n_bins = 0
    for i in range(n):
        b = floor_int(a[i] / run_bin) - lo_bin
        if b + 1 > n_bins:
            n_bins = b + 1
    for i in range(n_bins):
        counts[i] = 0
    for i in range(n):
        counts[floor_int(a[i] / run_bin) - lo_bin] += 1
    if not most:
        c = floor_int(centre / run_bin) - lo_bin
    run_first = -1
    last = -1
    points = 0
    for i in range(n_bins + 1):
        if i < n_bins and counts[i] == 0:
            continue
        if i < n_bins and run_first >= 0 and i - last <= run_gap + 1:
            last = i
            points += counts[i]
            continue
        if run_first >= 0:  # the run [run_first, last] ends
            if most:
                key = points
                if key > best_key:
                    best_key, best_first, best_last = key, run_first, last
            else:
                key = 0 if run_first <= c <= last else min(labs(run_first - c), labs(last - c))
                if best_key < 0 or key < best_key:
                    best_key, best_first, best_last = key, run_first, last
        if i < n_bins:
            run_first = last = i
            points = counts[i]
    lo[0] = INFINITY
    hi[0] = -INFINITY
    cdef double b_lo = (best_first + lo_bin) * run_bin, b_hi = (best_last + lo_bin + 1) * run_bin
    for i in range(n):
        x = a[i]
        if x >= b_lo and x < b_hi:
            if x < lo[0]:
                lo[0] = x
            if x > hi[0]:
                hi[0] = x


cdef struct Verdict:
    int code
    double a
    double b
    double top


cdef Verdict judge_one(ShapeRules r, double* h, double* lat, double* rad, intp n, bint cut_left, bint cut_right,
                       double seen_above, double* scratch, double* scratch2, double* scratch3, intp* counts,
                       double* sums) noexcept:
    cdef Verdict v
    cdef intp i, m, k, n_bins, filled
    cdef double top = -INFINITY, h_lo, h_hi, centre, head_width, s_lo, s_hi, width, lo, hi, x, offset, l_lo, l_hi
    cdef double seen_lo, seen_hi
    for i in range(n):
        if h[i] > top:
            top = h[i]
    v.code, v.a, v.b, v.top = SHAPE_OK, 0.0, 0.0, top
    # The head: the run of the head band with the most points.
    m = 0
    for i in range(n):
        if h[i] >= top - r.head_band:
            scratch[m] = lat[i]
            m += 1
    run_of(scratch, m, r.run_bin, r.run_gap, True, 0.0, &h_lo, &h_hi, counts)
    k = 0
    for i in range(m):
        if scratch[i] >= h_lo and scratch[i] <= h_hi:
            scratch[k] = scratch[i]
            k += 1
    centre = quantile(scratch, k, 0.5)
    head_width = h_hi - h_lo
    if head_width > r.max_head_width:
        v.code, v.a = HEAD_TOO_WIDE, head_width
        return v
    if head_width < r.min_head_width:
        v.code, v.a = HEAD_TOO_NARROW, head_width
        return v
    m = 0
    for i in range(n):
        if h[i] <= top - r.shoulder_top and h[i] >= top - r.shoulder_bottom:
            scratch[m] = lat[i]
            m += 1
    if m < 4:
        v.code = NO_SHOULDERS
        return v
    run_of(scratch, m, r.run_bin, r.run_gap, False, centre, &s_lo, &s_hi, counts)
    width = s_hi - s_lo
    if width < r.min_shoulder_width:
        v.code, v.a = SHOULDERS_TOO_NARROW, width
        return v
    if cut_left or cut_right:
        if cut_left and s_lo > h_lo - r.shoulder_step / 2:
            v.code = NO_RIGHT_SHOULDER
            return v
        if cut_right and s_hi < h_hi + r.shoulder_step / 2:
            v.code = NO_LEFT_SHOULDER
            return v
    elif width < head_width + r.shoulder_step:
        v.code, v.a, v.b = SHOULDERS_NOT_WIDER, width, head_width
        return v
    lo, hi = max(r.torso_low * top, seen_above), r.torso_high * top
    if hi - lo >= r.torso_bin:
        n_bins = max(1, <intp>rint((hi - lo) / r.torso_bin))
        for i in range(n_bins + 1):
            counts[i] = 0
        m = 0
        for i in range(n):
            if h[i] >= lo and h[i] < hi:
                k = <intp>((h[i] - lo) / (hi - lo) * n_bins)
                counts[min(k, n_bins)] += 1
                scratch[m] = lat[i]
                m += 1
        filled = 0
        for i in range(n_bins + 1):
            if counts[i]:
                filled += 1
        if filled < r.torso_fill * n_bins:
            v.code, v.a, v.b = TORSO_SPARSE, filled, n_bins
            return v
        offset = quantile(scratch, m, 0.5) - centre
        if fabs(offset) > r.max_head_offset:
            v.code, v.a = HEAD_BESIDE_TORSO, fabs(offset)
            return v
    m = 0
    seen_lo, seen_hi = INFINITY, -INFINITY
    for i in range(n):
        if h[i] >= r.leg_low * top and h[i] < r.leg_high * top:
            scratch[m] = lat[i]
            m += 1
            seen_lo, seen_hi = min(seen_lo, h[i]), max(seen_hi, h[i])
    if seen_above <= r.leg_low * top and m >= r.leg_min_points and seen_hi - seen_lo >= r.leg_min_span * (r.leg_high - r.leg_low) * top:
        l_lo = quantile(scratch, m, 0.05)
        l_hi = quantile(scratch, m, 0.95)
        if l_hi - l_lo < r.min_leg_width:
            v.code, v.a = POLE_LEGS, l_hi - l_lo
            return v
    m = 0
    for i in range(n):
        if h[i] >= r.flat_band_low * top and h[i] < r.torso_high * top:
            scratch[m] = lat[i]
            scratch2[m] = h[i]
            scratch3[m] = rad[i]
            m += 1
    x = flatness(r, scratch, scratch2, scratch3, m, counts, sums)
    if x >= 0 and x < r.flat_rms:
        v.code, v.a = FLAT_FACE, x
        return v
    v.a, v.b = head_width, width
    return v


cdef double flatness(ShapeRules r, double* lat, double* h, double* rad, intp n, intp* counts, double* sums) noexcept:
    """RMS of the strip means of the points' distances from their least-squares plane radial = c0 + c1 lat +
    c2 h, or -1 when there are too few (see person_shape._flatness)."""
    cdef intp i, j, s, s_lo = 0, n_strips = 0, full = 0, first = -1, last = -1
    cdef double h_lo = INFINITY, h_hi = -INFINITY, m[3][4], f, t, res, total = 0.0
    if n < r.flat_min_bins * r.flat_min_points:
        return -1
    for i in range(n):
        h_lo, h_hi = min(h_lo, h[i]), max(h_hi, h[i])
    if h_hi - h_lo < r.flat_min_size:
        return -1
    # Normal equations [1, lat, h]^T [1, lat, h] c = [1, lat, h]^T rad, by Gaussian elimination with pivoting.
    for i in range(3):
        for j in range(4):
            m[i][j] = 0.0
    for i in range(n):
        m[0][0] += 1.0
        m[0][1] += lat[i]
        m[0][2] += h[i]
        m[0][3] += rad[i]
        m[1][1] += lat[i] * lat[i]
        m[1][2] += lat[i] * h[i]
        m[1][3] += lat[i] * rad[i]
        m[2][2] += h[i] * h[i]
        m[2][3] += h[i] * rad[i]
    m[1][0] = m[0][1]
    m[2][0] = m[0][2]
    m[2][1] = m[1][2]
    for i in range(3):
        s = i
        for j in range(i + 1, 3):
            if fabs(m[j][i]) > fabs(m[s][i]):
                s = j
        if m[s][i] == 0.0:
            return -1  # all points in one vertical line: no face at all
        for j in range(4):
            t = m[i][j]; m[i][j] = m[s][j]; m[s][j] = t
        for j in range(i + 1, 3):
            f = m[j][i] / m[i][i]
            for s in range(i, 4):
                m[j][s] -= f * m[i][s]
    cdef double c2 = m[2][3] / m[2][2]
    cdef double c1 = (m[1][3] - m[1][2] * c2) / m[1][1]
    cdef double c0 = (m[0][3] - m[0][1] * c1 - m[0][2] * c2) / m[0][0]
    for i in range(n):
        s = floor_int(lat[i] / r.flat_bin)
        if i == 0 or s < s_lo:
            s_lo = s
    for i in range(n):
        s = floor_int(lat[i] / r.flat_bin) - s_lo
        if s + 1 > n_strips:
            n_strips = s + 1
    for i in range(n_strips):
        counts[i] = 0
        sums[i] = 0.0
    for i in range(n):
        s = floor_int(lat[i] / r.flat_bin) - s_lo
        counts[s] += 1
        sums[s] += rad[i] - (c0 + c1 * lat[i] + c2 * h[i])
    for i in range(n_strips):
        if counts[i] >= r.flat_min_points:
            full += 1
            if first < 0:
                first = i
            last = i
            res = sums[i] / counts[i]
            total += res * res
    if full < r.flat_min_bins or last - first + 1 < r.flat_min_size / r.flat_bin:
        return -1
    return sqrt(total / full)


def judge_shape(ShapeRules rules, height, lateral, radial,
                bint cut_left, bint cut_right, double seen_above):
    """(code, a, b, top): SHAPE_OK with the head's and the shoulders' widths and the top of the points judged,
    or the failed test's code with its figures (see pfd.perception.person_shape.judge, which words them). A failure at the head or the shoulders
    (code <= UPPER_FAILURES) is judged once more without the points over the shoulders in the top's own
    strip, a raised arm; the first failure is kept unless that passes."""
    cdef intp n = height.shape[0], i, k, cap
    if n == 0:
        return NO_SHOULDERS, 0.0, 0.0, 0.0
    h_a = np.ascontiguousarray(height, dtype=np.float64)
    l_a = np.ascontiguousarray(lateral, dtype=np.float64)
    r_a = np.ascontiguousarray(radial, dtype=np.float64)
    # Bins of every test: across the lateral span, and the torso's over the height.
    cap = 4 + <intp>max(float(np.ptp(l_a)) / min(rules.run_bin, rules.flat_bin), float(h_a.max()) / rules.torso_bin)
    work = np.empty((7, max(n, cap)), dtype=np.float64)
    counts_a = np.empty(cap, dtype=np.intp)
    cdef double[::1] h = h_a, l = l_a, rd = r_a
    cdef double[:, ::1] w = work
    cdef intp[::1] counts = counts_a
    cdef Verdict first = judge_one(rules, &h[0], &l[0], &rd[0], n, cut_left, cut_right, seen_above, &w[0, 0], &w[1, 0], &w[2, 0], &counts[0], &w[6, 0])
    if first.code == SHAPE_OK or first.code > UPPER_FAILURES:
        return first.code, first.a, first.b, first.top
    cdef double top = -INFINITY, lo, hi
    for i in range(n):
        top = max(top, h[i])
    k = 0
    for i in range(n):
        if h[i] >= top - rules.head_band:
            w[0, k] = l[i]
            k += 1
    run_of(&w[0, 0], k, rules.run_bin, rules.run_gap, True, 0.0, &lo, &hi, &counts[0])
    k = 0
    for i in range(n):
        if not (h[i] > top - rules.shoulder_bottom and l[i] >= lo and l[i] < hi):
            w[3, k], w[4, k], w[5, k] = h[i], l[i], rd[i]
            k += 1
    if k == 0 or k == n:
        return first.code, first.a, first.b, first.top
    cdef Verdict second = judge_one(rules, &w[3, 0], &w[4, 0], &w[5, 0], k, cut_left, cut_right, seen_above, &w[0, 0], &w[1, 0], &w[2, 0], &counts[0], &w[6, 0])
    if second.code == SHAPE_OK:
        return second.code, second.a, second.b, second.top
    return first.code, first.a, first.b, first.top


def claim_points(const float[:] forward, const float[:] left, const float[:] height, const double[:] axis_f,
                 const double[:] axis_l, double head_radius, double arm_drop, double arm_reach, double body_radius,
                 double hip_fraction, double hip_radius):
    """Which head's person each point of a cluster is (see pfd.perception.detector._judge_heads): its nearest
    head's, if within that head's reach at its height (``arm_reach`` down to ``arm_drop`` below the head's
    top, ``body_radius`` down to ``hip_fraction`` of it, ``hip_radius`` below). A head's top is the highest
    point it is nearest to within ``head_radius``. Returns (owner per point, -1 for none; top per head, -inf
    when no point is near it)."""
    cdef intp n = forward.shape[0], heads = axis_f.shape[0], i, k, best
    cdef double d2, best_d2, df, dl, h, top, reach
    owner_a = np.empty(n, dtype=np.intp)
    dist_a = np.empty(n, dtype=np.float64)
    tops_a = np.full(heads, -np.inf, dtype=np.float64)
    cdef intp[:] owner = owner_a
    cdef double[:] dist = dist_a, tops = tops_a
    for i in range(n):
        best, best_d2 = 0, INFINITY
        for k in range(heads):
            df = forward[i] - axis_f[k]
            dl = left[i] - axis_l[k]
            d2 = df * df + dl * dl
            if d2 < best_d2:
                best, best_d2 = k, d2
        owner[i] = best
        dist[i] = sqrt(best_d2)
        if dist[i] <= head_radius and height[i] > tops[best]:
            tops[best] = height[i]
    for i in range(n):
        k = owner[i]
        top = tops[k]
        h = height[i]
        if h >= top - arm_drop:
            reach = arm_reach
        elif h >= hip_fraction * top:
            reach = body_radius
        else:
            reach = hip_radius
        if not dist[i] <= reach:
            owner[i] = -1
    return owner_a, tops_a


def person_points(const intp[:] sel, const intp[:] index, const float[:] height, const float[:] forward,
                  const float[:] left, const intp[:] pixels, intp cols, range_cut, double top, double head_band,
                  intp left_col, intp right_col, intp bottom_row, double ux, double uy, const float[:] x,
                  const float[:] y, const float[:] z):
    """The measurements of the points ``sel`` (into the kept points; ``index`` maps them to the cloud) claimed
    by a head whose top is ``top``, without those above it (see pfd.perception.detector._person): a dict of
    their heights and positions across (``lateral``) and along (``radial``) the line of sight (ux, uy), the
    highest one, the head band's top image row, its centroid (optical frame), how many run beyond the range
    limit, whether any lies at or beyond the left or right column given, the highest point on the bottom
    rows, the medians of their floor coordinates and their image box (subsampled pixels)."""
    cdef intp n = sel.shape[0], i, j, k = 0, pix, row, col, top_row = -1, cut = 0, best = 0
    cdef intp r0 = 0, r1 = 0, c0 = 0, c1 = 0
    cdef bint at_left = False, at_right = False
    cdef double hh, seen_above = 0.0, sx = 0.0, sy = 0.0, sz = 0.0, best_h = -INFINITY
    cdef intp head_n = 0
    cdef const unsigned char[:] cuts
    if range_cut is not None:
        cuts = range_cut.view(np.uint8)
    h_a = np.empty(n, dtype=np.float32)
    lat_a = np.empty(n, dtype=np.float64)
    rad_a = np.empty(n, dtype=np.float64)
    fl_a = np.empty((2, n), dtype=np.float64)
    cdef float[:] hs = h_a
    cdef double[:] lat = lat_a, rad = rad_a
    cdef double[:, ::1] fl = fl_a
    for j in range(n):
        i = sel[j]
        hh = height[i]
        if hh > top:  # a neighbour's arm over this head
            continue
        pix = pixels[index[i]]
        row = pix // cols
        col = pix - row * cols
        if k == 0:
            r0 = r1 = row
            c0 = c1 = col
        else:
            r0, r1, c0, c1 = min(r0, row), max(r1, row), min(c0, col), max(c1, col)
        if hh >= top - head_band:
            if top_row < 0 or row < top_row:
                top_row = row
            sx += x[index[i]]
            sy += y[index[i]]
            sz += z[index[i]]
            head_n += 1
        if range_cut is not None and cuts[index[i]]:
            cut += 1
        if col <= left_col:
            at_left = True
        if col >= right_col:
            at_right = True
        if row >= bottom_row and hh > seen_above:
            seen_above = hh
        if hh > best_h:
            best_h, best = hh, k
        hs[k] = height[i]
        lat[k] = ux * left[i] - uy * forward[i]
        rad[k] = ux * forward[i] + uy * left[i]
        fl[0, k] = forward[i]
        fl[1, k] = left[i]
        k += 1
    if k == 0:
        return None
    return {
        "height": h_a[:k], "lateral": lat_a[:k], "radial": rad_a[:k], "highest": best, "top_row": top_row,
        "head": (sx / head_n, sy / head_n, sz / head_n) if head_n else None, "cut": cut, "at_left": at_left,
        "at_right": at_right, "seen_above": seen_above, "median": (quantile(&fl[0, 0], k, 0.5), quantile(&fl[1, 0], k, 0.5)),
        "box": (r0, c0, r1, c1), "n": k,
    }


def local_peaks(const float[:, :] hmap, intp radius, double low, double high):
    """Cells of ``hmap`` no lower than any within ``radius`` cells along both axes (a (2 radius + 1)-square
    window, -inf beyond the edges) and between ``low`` and ``high``, in raster order: (rows, columns)."""
    cdef intp rows = hmap.shape[0], cols = hmap.shape[1], i, j, a, b, n = 0
    cdef float v, lo = <float>low, hi = <float>high
    cdef bint peak
    out_a = np.empty((2, rows * cols), dtype=np.intp)
    cdef intp[:, ::1] out = out_a
    for i in range(rows):
        for j in range(cols):
            v = hmap[i, j]
            if not (v >= lo and v <= hi):
                continue
            peak = True
            for a in range(max(0, i - radius), min(rows, i + radius + 1)):
                for b in range(max(0, j - radius), min(cols, j + radius + 1)):
                    if hmap[a, b] > v:
                        peak = False
                        break
                if not peak:
                    break
            if peak:
                out[0, n] = i
                out[1, n] = j
                n += 1
    return out_a[0, :n], out_a[1, :n]
