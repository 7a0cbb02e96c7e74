# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The simulated sensors' inner loops, compiled: ray intervals against prisms and elliptic cylinders, the
level depth camera's image and the laser's beams.

Each interval is computed with the same operations in the same order as the array code of
:mod:`pfd.sim_drivers.raycast` (built with -ffp-contract=off), so an image or a scan is the same to the last
bit as the straightforward references the tests hold, and as the general per-pixel renderer.
"""

import numpy as np

from libc.math cimport sqrt, INFINITY, NAN

ctypedef Py_ssize_t intp


cdef inline void prism_interval(const double[:, :, :] normals, const double[:, :] offsets, intp p, double ox, double oy,
                                double dx, double dy, double* s_in, double* s_out) noexcept:
    """Cyrus-Beck clipping of the ray (ox, oy) + s (dx, dy) against prism p's half-planes (padding edges, of
    zero normal and infinite offset, constrain nothing)."""
    cdef intp e, n_edges = normals.shape[1]
    cdef double nx, ny, den, num, s, lo = -INFINITY, hi = INFINITY
    cdef bint outside = False
    for e in range(n_edges):
        nx = normals[p, e, 0]
        ny = normals[p, e, 1]
        den = nx * dx + ny * dy
        num = offsets[p, e] - (nx * ox + ny * oy)
        if den < 0:
            s = num / den
            if s > lo:
                lo = s
        elif den > 0:
            s = num / den
            if s < hi:
                hi = s
        elif num < 0:  # parallel to the edge and outside it
            outside = True
    s_in[0] = INFINITY if outside else lo
    s_out[0] = hi


cdef inline void ellipse_interval(double pu, double pv, double c, double ux, double uy, double inv_a, double inv_b,
                                  double dx, double dy, double* s_in, double* s_out) noexcept:
    """|p + s q|^2 = 1 in the ellipse's unit-circle frame (p = (pu, pv), c = |p|^2 - 1): the roots, NaN on a
    miss."""
    cdef double du = (ux * dx + uy * dy) * inv_a
    cdef double dv = (ux * dy - uy * dx) * inv_b
    cdef double qq = du * du + dv * dv
    cdef double minus_b = -(pu * du + pv * dv)
    cdef double disc = minus_b * minus_b - qq * c
    cdef double root = sqrt(disc) if disc >= 0 else NAN
    s_in[0] = (minus_b - root) / qq
    s_out[0] = (minus_b + root) / qq


cdef inline void ellipse_origin(double ox, double oy, double cx, double cy, double ux, double uy, double inv_a,
                                double inv_b, double* pu, double* pv, double* c) noexcept:
    cdef double px = ox - cx, py = oy - cy
    pu[0] = (px * ux + py * uy) * inv_a
    pv[0] = (py * ux - px * uy) * inv_b
    c[0] = pu[0] * pu[0] + pv[0] * pv[0] - 1.0


def render_level(float[:, ::1] depth, const double[:] slopes, double ox, double oy, double c, double s, double max_range,
                 const double[:, :, :] normals, const double[:, :] offsets, const float[:, :] prism_lo,
                 const float[:, :] prism_hi, const double[:] cx, const double[:] cy, const double[:] ux,
                 const double[:] uy, const double[:] inv_a, const double[:] inv_b, const float[:, :] part_lo,
                 const float[:, :] part_hi, const signed char[:] material, bint marks):
    """Draw every prism and elliptic cylinder into ``depth`` (rows x columns, holding the bare floor) as seen by
    a level camera at (ox, oy) looking along (c, s): column u casts the ray (c + a s, s - a c) (a = slopes[u],
    the ray parameter is the optical depth), and object j covers row r between depths lo[j, r] and hi[j, r].
    A pixel keeps the nearest surface. With ``marks``, returns for each material (1-7) of the parts the sorted
    flat indices of the pixels that show one of its parts (else None)."""
    cdef intp rows = depth.shape[0], width = depth.shape[1], n_p = offsets.shape[0], n_e = cx.shape[0]
    cdef intp n = n_p + n_e, j, u, r, u0, u1
    cdef double dx, dy, s_in, s_out, pu, pv, cc
    cdef float near, far, lo, hi, near_min, far_max
    near_a = np.empty((n, width), dtype=np.float32)
    far_a = np.empty((n, width), dtype=np.float32)
    cdef float[:, ::1] near_h = near_a, far_h = far_a
    dirs_a = np.empty((2, width), dtype=np.float64)
    cdef double[:, ::1] d = dirs_a
    for u in range(width):
        d[0, u] = slopes[u] * s + c
        d[1, u] = slopes[u] * -c + s
    span_a = np.empty((n, 2), dtype=np.intp)
    cdef intp[:, ::1] span = span_a
    for j in range(n):
        u0, u1 = width, 0
        if j >= n_p:
            ellipse_origin(ox, oy, cx[j - n_p], cy[j - n_p], ux[j - n_p], uy[j - n_p], inv_a[j - n_p], inv_b[j - n_p], &pu, &pv, &cc)
        for u in range(width):
            if j < n_p:
                prism_interval(normals, offsets, j, ox, oy, d[0, u], d[1, u], &s_in, &s_out)
            else:
                ellipse_interval(pu, pv, cc, ux[j - n_p], uy[j - n_p], inv_a[j - n_p], inv_b[j - n_p], d[0, u], d[1, u], &s_in, &s_out)
            if s_in < 0.0:
                s_in = 0.0
            if s_out > max_range:
                s_out = max_range
            if s_in <= s_out:
                near_h[j, u] = <float>s_in
                far_h[j, u] = <float>s_out
                if u < u0:
                    u0 = u
                u1 = u + 1
            else:
                near_h[j, u] = INFINITY
                far_h[j, u] = -INFINITY
        span[j, 0] = u0
        span[j, 1] = u1
    for j in range(n):
        u0, u1 = span[j, 0], span[j, 1]
        if u0 >= u1:
            continue
        near_min, far_max = INFINITY, -INFINITY
        for u in range(u0, u1):
            near_min = min(near_min, near_h[j, u])
            far_max = max(far_max, far_h[j, u])
        for r in range(rows):
            if j < n_p:
                lo, hi = prism_lo[j, r], prism_hi[j, r]
            else:
                lo, hi = part_lo[j - n_p, r], part_hi[j - n_p, r]
            if lo > far_max or hi < near_min or lo > hi:
                continue
            for u in range(u0, u1):
                near = near_h[j, u] if near_h[j, u] > lo else lo
                far = far_h[j, u] if far_h[j, u] < hi else hi
                if near <= far and near < depth[r, u]:
                    depth[r, u] = near
    if not marks:
        return None
    bits_a = np.zeros(rows * width, dtype=np.uint8)
    cdef unsigned char[::1] bits = bits_a
    cdef unsigned char wanted = 0
    for j in range(n_p, n):
        if material[j - n_p] == 0 or span[j, 0] >= span[j, 1]:
            continue
        wanted |= 1 << material[j - n_p]
        for r in range(rows):
            lo = part_lo[j - n_p, r]
            hi = part_hi[j - n_p, r]
            if lo > hi:
                continue
            for u in range(span[j, 0], span[j, 1]):
                near = near_h[j, u] if near_h[j, u] > lo else lo
                far = far_h[j, u] if far_h[j, u] < hi else hi
                if near <= far and near == depth[r, u] and near < INFINITY:
                    bits[r * width + u] |= 1 << material[j - n_p]
    marked = {}
    cdef intp m, count, p, total = rows * width
    cdef intp[::1] out
    for m in range(1, 8):
        if not wanted & (1 << m):
            continue
        count = 0
        for p in range(total):
            if bits[p] & (1 << m):
                count += 1
        if count == 0:
            continue
        pixels_a = np.empty(count, dtype=np.intp)
        out = pixels_a
        count = 0
        for p in range(total):
            if bits[p] & (1 << m):
                out[count] = p
                count += 1
        marked[m] = pixels_a
    return marked


def cast_beams(const double[:] dx, const double[:] dy, double ox, double oy, const double[:, :, :] normals,
               const double[:, :] offsets, const double[:] cx, const double[:] cy, const double[:] ux,
               const double[:] uy, const double[:] inv_a, const double[:] inv_b, double range_max):
    """Per beam (ox, oy) + s (dx, dy), the range to the first prism or elliptic cylinder it meets ahead (0
    from inside one), inf when none is within ``range_max``; the objects given are those covering the scan's
    height."""
    cdef intp n = dx.shape[0], n_p = offsets.shape[0], n_e = cx.shape[0], i, j
    cdef double s_in, s_out, best, pu, pv, cc
    ranges_a = np.full(n, np.inf)
    cdef double[::1] ranges = ranges_a
    origins_a = np.empty((n_e, 3), dtype=np.float64)
    cdef double[:, ::1] origin = origins_a
    for j in range(n_e):
        ellipse_origin(ox, oy, cx[j], cy[j], ux[j], uy[j], inv_a[j], inv_b[j], &origin[j, 0], &origin[j, 1], &origin[j, 2])
    for i in range(n):
        best = INFINITY
        for j in range(n_p):
            prism_interval(normals, offsets, j, ox, oy, dx[i], dy[i], &s_in, &s_out)
            if s_in <= s_out and s_out >= 0:
                best = min(best, max(s_in, 0.0))
        for j in range(n_e):
            ellipse_interval(origin[j, 0], origin[j, 1], origin[j, 2], ux[j], uy[j], inv_a[j], inv_b[j], dx[i], dy[i], &s_in, &s_out)
            if s_in <= s_out and s_out >= 0:
                best = min(best, max(s_in, 0.0))
        ranges[i] = INFINITY if best > range_max else best
    return ranges_a


def edge_pairs(const float[:, ::1] depth, float factor):
    """The pixels at a depth edge, each with the neighbour across it: pixels with a 4-neighbour more than
    ``factor`` times the nearer depth of the two away (both returning), in raster order, and per pixel the
    first such neighbour of right, left, below, above."""
    cdef intp rows = depth.shape[0], width = depth.shape[1], r, u, n = 0, partner
    cdef float a
    pixels_a = np.empty(rows * width, dtype=np.intp)
    partners_a = np.empty(rows * width, dtype=np.intp)
    cdef intp[::1] pixels = pixels_a, partners = partners_a
    for r in range(rows):
        for u in range(width):
            a = depth[r, u]
            if not a < INFINITY:  # no return: never at an edge, whatever its neighbours
                continue
            if u + 1 < width and is_edge(a, depth[r, u + 1], factor):
                partner = r * width + u + 1
            elif u > 0 and is_edge(a, depth[r, u - 1], factor):
                partner = r * width + u - 1
            elif r + 1 < rows and is_edge(a, depth[r + 1, u], factor):
                partner = (r + 1) * width + u
            elif r > 0 and is_edge(a, depth[r - 1, u], factor):
                partner = (r - 1) * width + u
            else:
                continue
            pixels[n] = r * width + u
            partners[n] = partner
            n += 1
    return pixels_a[:n], partners_a[:n]


cdef inline bint is_edge(float a, float b, float factor) noexcept:
    cdef float near = a if a < b else b, far = a if a > b else b
    return far > near * factor and far < INFINITY


def finish_depth(const float[::1] clean, const unsigned short[::1] bits, const float[::1] quantiles, float sigma,
                 float min_range, float max_range):
    """The depth image with Gaussian noise of sigma * z^2 (a standard normal sample per pixel: the quantile
    its 16 random bits index; no noise when ``bits`` is empty), NaN where the result is outside
    [min_range, max_range] or there was no return."""
    cdef intp n = clean.shape[0], i
    cdef bint noise = bits.shape[0] > 0
    cdef float z, v
    out_a = np.empty(n, dtype=np.float32)
    cdef float[::1] out = out_a
    for i in range(n):
        z = clean[i]
        if not z < INFINITY:  # no return (arithmetic on inf would only make a slow NaN of it)
            out[i] = NAN
            continue
        if noise:
            v = quantiles[bits[i]] * sigma
            v = v * z
            v = v * z
            v = v + z
        else:
            v = z
        out[i] = v if (v >= min_range and v <= max_range) else NAN
    return out_a
