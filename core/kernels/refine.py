"""Stage 6's objective and its pose gradient in one compiled pass over the points (CPU, float64).

The refinement objective of :mod:`core.estimator.refine` is, per point ``i`` of view ``v``,

    x_cam = A_v p_i + b_v,   (u, w) = project(K_v, x_cam),
    term_i = bilinear(q, u, w) · k_i - bilinear(D, u, w),

with ``bilinear`` the lookup of ``grid_sample(..., align_corners=False,
padding_mode="border")`` (pixel centres at integers; positions clamped to ``[0, r - 1]``,
the gradient zero where clamped; corners past the last row or column weigh nothing). The
torch path evaluates it with ``grid_sample`` and differentiates the whole chain with autograd:
per evaluation ~25 ms on one CPU thread for ~80,000 points, most of it memory traffic of
(V, E + 1, n) intermediates. Here one loop per point reads the 4 corners' ``E + 1`` values,
forms the value and its derivative by the chain rule in closed form (bilinear weights,
projection Jacobian), and accumulates ``dJ/dA_v`` (3 x 3) and ``dJ/db_v`` (3); the chain
from ``(A_v, b_v)`` to the 6 pose parameters stays in torch (a few 4 x 4 products).
~4-5x faster per evaluation; the value and gradient equal the torch path's to float64
rounding (relative 1e-13: sums in another order), which is all that distinguishes the BFGS
iterates.

Compiled with numba on first use (a few seconds once; cached on disk afterwards).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["BUF_COLUMNS", "CORNER_COLUMNS", "keyed_lookup_grad", "missing_denominators"]


@numba.njit(inline="always", error_model="numpy")
def _projected(pts, A, b, K, v, i):
    """Point i of view v in the camera frame, ``(X, Y, Z)``, and ``K (X, Y, Z)``."""
    p0, p1, p2 = pts[v, i, 0], pts[v, i, 1], pts[v, i, 2]
    X = A[v, 0, 0] * p0 + A[v, 0, 1] * p1 + A[v, 0, 2] * p2 + b[v, 0]
    Y = A[v, 1, 0] * p0 + A[v, 1, 1] * p1 + A[v, 1, 2] * p2 + b[v, 1]
    Z = A[v, 2, 0] * p0 + A[v, 2, 1] * p1 + A[v, 2, 2] * p2 + b[v, 2]
    a0 = K[v, 0, 0] * X + K[v, 0, 1] * Y + K[v, 0, 2] * Z
    a1 = K[v, 1, 0] * X + K[v, 1, 1] * Y + K[v, 1, 2] * Z
    a2 = K[v, 2, 0] * X + K[v, 2, 1] * Y + K[v, 2, 2] * Z
    return Z, a0, a1, a2


BUF_COLUMNS = 10
"""Per-point scratch values of :func:`keyed_lookup_grad` (its ``buf`` argument)."""

CORNER_COLUMNS = 5
"""Per-point values :func:`keyed_lookup_grad` keeps between calls (its ``corners``)."""


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})
def keyed_lookup_grad(
    pts: np.ndarray,
    lengths: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    K: np.ndarray,
    img: np.ndarray,
    keys: np.ndarray,
    outside: bool,
    outside_value: float,
    gA: np.ndarray,
    gb: np.ndarray,
    buf: np.ndarray,
    resume: np.ndarray,
    corners: np.ndarray,
) -> float:
    """Sum over the points of ``q(u) · k - D(u)`` and its gradient in ``A`` and ``b``.

    Three passes per view: the positions (branch-free, so that LLVM vectorises them), the
    corners' lookups and key products (gathers), the pose gradient (branch-free); the same
    arithmetic in the same order as one loop doing all three per point, 1.3x faster.

    Args:
        pts: (V, n, 3) float64 object-frame points (mm); the first ``lengths[v]`` of view v
            are real, the rest padding (skipped).
        lengths: (V,) int64.
        A, b: (V, 3, 3), (V, 3) float64: ``x_cam = A p + b`` (``cam_T_world @ world_T_obj``).
        K: (V, 3, 3) float64 crop intrinsics (pixel centres at integers).
        img: (V, r, r, E + 1) float32 or float64, channels last: the queries and ``D`` (NaN
            where not computed yet; a NaN read makes the sum NaN); read into float64.
        keys: (V, n, E) float32 or float64, the points' keys (read into float64: float32
            storage gives the same sums with half the memory traffic, ~12 % faster).
        outside: points projecting off ``[-0.5, r - 0.5]^2`` or with ``z <= 0`` add
            ``outside_value`` (no gradient) instead of their lookup. (Without it, a point
            at the camera centre, whose projection is 0 / 0, reads column or row 0 with no
            gradient: torch's ``grid_sample`` backward crashes on such a NaN position.)
        gA, gb: (V, 3, 3), (V, 3) float64 outputs: ``d sum / d A``, ``d sum / d b``.
        buf: (:data:`BUF_COLUMNS`, >= n) float64 scratch (one row per quantity: contiguous
            per point, so that the passes vectorise their loads and stores).
        resume: (2,) float64 in and out: the view to start at and the sum of the views
            before it (``[0, 0]`` for a whole evaluation). When view ``v``'s lookups read a
            NaN, it is set to ``[v, sum of views < v]``: called again with it (after ``D``
            is filled) the pass goes on at view ``v``, the gradients of the views before it
            kept, with the same arithmetic as one pass.
        corners: (V, >= n, :data:`CORNER_COLUMNS`) float64 in and out, per point: the cell
            ``y0 * r + x0`` of its last lookup (-1: none) and its 4 corners' ``q · k - D``
            there. A point whose position stays in that cell (most points, most of a BFGS
            run: the median evaluation keeps >99.9 % of them) reads them instead of the 52
            values and 48 products (the same numbers, as ``D`` never changes once computed).

    Returns:
        The sum over the real points (float64; the objective is it over the point count), or
        NaN (and NaN gradients from the view that read it on) once a view's lookups read a
        NaN.
    """
    V = pts.shape[0]
    r = img.shape[1]
    E = img.shape[3] - 1
    lim = r - 1.0
    hi = r - 0.5
    scale = 2.0 / r
    total = resume[1]
    for v in range(int(resume[0]), V):
        before = total
        n = lengths[v]
        fx, sk, cx = K[v, 0, 0], K[v, 0, 1], K[v, 0, 2]
        k10, fy, cy = K[v, 1, 0], K[v, 1, 1], K[v, 1, 2]
        k20, k21, k22 = K[v, 2, 0], K[v, 2, 1], K[v, 2, 2]
        # pass 1: projection, grid_sample's normalise / unnormalise round trip, border
        # clamping (a NaN position reads pixel 0 with no gradient)
        for i in range(n):
            Z, a0, a1, a2 = _projected(pts, A, b, K, v, i)
            u = a0 / a2
            w = a1 / a2
            ix = (((u + 0.5) * scale - 1.0 + 1.0) * r - 1.0) / 2.0
            iy = (((w + 0.5) * scale - 1.0 + 1.0) * r - 1.0) / 2.0
            in_x = (ix > 0.0) & (ix < lim)
            in_y = (iy > 0.0) & (iy < lim)
            buf[0, i] = ix if in_x else (lim if ix >= lim else 0.0)
            buf[1, i] = iy if in_y else (lim if iy >= lim else 0.0)
            buf[2, i] = 1.0 if in_x else 0.0
            buf[3, i] = 1.0 if in_y else 0.0
            buf[4, i] = u
            buf[5, i] = w
            buf[6, i] = a2
            seen = (Z > 0.0) & (u >= -0.5) & (u <= hi) & (w >= -0.5) & (w <= hi)
            buf[9, i] = 1.0 if seen else 0.0
        # pass 2: the corners' q · k - D; a corner past the last row or column weighs nothing
        for i in range(n):
            if outside and buf[9, i] == 0.0:
                total += outside_value
                buf[7, i] = 0.0
                buf[8, i] = 0.0
                continue
            ix = buf[0, i]
            iy = buf[1, i]
            x0 = int(ix)  # ix >= 0: the floor
            y0 = int(iy)
            tx = ix - x0
            ty = iy - y0
            cell = np.float64(y0 * r + x0)
            if corners[v, i, 0] == cell:  # the point's cell of the last pass: its products
                s00 = corners[v, i, 1]
                s01 = corners[v, i, 2]
                s10 = corners[v, i, 3]
                s11 = corners[v, i, 4]
            else:
                x1 = min(x0 + 1, r - 1)  # clamped reads, zeroed below
                y1 = min(y0 + 1, r - 1)
                s00 = -np.float64(img[v, y0, x0, E])
                s01 = -np.float64(img[v, y0, x1, E])
                s10 = -np.float64(img[v, y1, x0, E])
                s11 = -np.float64(img[v, y1, x1, E])
                for e in range(E):
                    k = np.float64(keys[v, i, e])
                    s00 += np.float64(img[v, y0, x0, e]) * k
                    s01 += np.float64(img[v, y0, x1, e]) * k
                    s10 += np.float64(img[v, y1, x0, e]) * k
                    s11 += np.float64(img[v, y1, x1, e]) * k
                if x1 == x0:
                    s01 = 0.0
                    s11 = 0.0
                if y1 == y0:
                    s10 = 0.0
                    s11 = 0.0
                if not (math.isnan(s00) or math.isnan(s01) or math.isnan(s10) or math.isnan(s11)):
                    corners[v, i, 0] = cell
                    corners[v, i, 1] = s00
                    corners[v, i, 2] = s01
                    corners[v, i, 3] = s10
                    corners[v, i, 4] = s11
            total += (1.0 - ty) * ((1.0 - tx) * s00 + tx * s01) + ty * ((1.0 - tx) * s10 + tx * s11)
            # d term / d (u, w); the position is u itself up to rounding
            buf[7, i] = ((1.0 - ty) * (s01 - s00) + ty * (s11 - s10)) * buf[2, i]
            buf[8, i] = ((1.0 - tx) * (s10 - s00) + tx * (s11 - s01)) * buf[3, i]
        if total != total:  # a D not computed yet: the caller fills it and calls again
            gA[v:] = np.nan
            gb[v:] = np.nan
            resume[0] = v
            resume[1] = before
            return total
        # pass 3: the gradient in (A, b); none where d term / d (u, w) is zero (also where
        # 1 / a2 is infinite: no 0 * inf)
        g00 = g01 = g02 = g10 = g11 = g12 = g20 = g21 = g22 = 0.0
        h0 = h1 = h2 = 0.0
        for i in range(n):
            du = buf[7, i]
            dw = buf[8, i]
            moves = (du != 0.0) | (dw != 0.0)
            inv = 1.0 / buf[6, i] if moves else 0.0
            da0 = du * inv
            da1 = dw * inv
            da2 = -(du * buf[4, i] + dw * buf[5, i]) * inv if moves else 0.0  # u may be NaN
            gX = fx * da0 + k10 * da1 + k20 * da2
            gY = sk * da0 + fy * da1 + k21 * da2
            gZ = cx * da0 + cy * da1 + k22 * da2
            p0, p1, p2 = pts[v, i, 0], pts[v, i, 1], pts[v, i, 2]
            g00 += gX * p0
            g01 += gX * p1
            g02 += gX * p2
            g10 += gY * p0
            g11 += gY * p1
            g12 += gY * p2
            g20 += gZ * p0
            g21 += gZ * p1
            g22 += gZ * p2
            h0 += gX
            h1 += gY
            h2 += gZ
        gA[v, 0, 0], gA[v, 0, 1], gA[v, 0, 2] = g00, g01, g02
        gA[v, 1, 0], gA[v, 1, 1], gA[v, 1, 2] = g10, g11, g12
        gA[v, 2, 0], gA[v, 2, 1], gA[v, 2, 2] = g20, g21, g22
        gb[v, 0], gb[v, 1], gb[v, 2] = h0, h1, h2
    return total


@numba.njit(cache=True, nogil=True, error_model="numpy")
def missing_denominators(
    pts: np.ndarray,
    lengths: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    todo: np.ndarray,
) -> int:
    """Mark the pixels whose ``D`` the lookups at this pose need and that are not computed.

    A point whose clamped position has floor ``(x, y)`` reads ``x .. x + 1`` and ``y .. y +
    1``; as :meth:`core.estimator.refine.RefineObjective._fill_denominators`, one pixel more on each
    side (``x - 1 .. x + 2``) is marked, for rounding. Per view: the floors in a padded
    image, a separable 4-wide dilation of it (columns, then rows), and the NaN test, instead
    of each point's 16 window pixels (5x faster, the same pixels).

    Args:
        pts, lengths, A, b, K: as :func:`keyed_lookup_grad`.
        D: (V, r, r) float32 or float64, NaN where not computed.
        todo: (V, r, r) bool output, set where needed and NaN (not cleared elsewhere).

    Returns:
        The number of pixels newly marked.
    """
    V = pts.shape[0]
    r = D.shape[1]
    count = 0
    hit = np.zeros((r + 3, r + 3), np.bool_)  # hit[y + 2, x + 2]: a floor at (x, y)
    cols = np.zeros((r + 3, r), np.bool_)  # any hit in x - 2 .. x + 1, per padded row
    for v in range(V):
        hit[:] = False
        for i in range(lengths[v]):
            _, a0, a1, a2 = _projected(pts, A, b, K, v, i)
            u = a0 / a2
            w = a1 / a2
            u = 0.0 if math.isnan(u) else min(max(u, 0.0), r - 1.0)
            w = 0.0 if math.isnan(w) else min(max(w, 0.0), r - 1.0)
            hit[int(math.floor(w)) + 2, int(math.floor(u)) + 2] = True
        for y in range(r + 3):
            for x in range(r):
                cols[y, x] = hit[y, x] | hit[y, x + 1] | hit[y, x + 2] | hit[y, x + 3]
        for y in range(r):
            for x in range(r):
                need = cols[y, x] | cols[y + 1, x] | cols[y + 2, x] | cols[y + 3, x]
                if need and math.isnan(D[v, y, x]) and not todo[v, y, x]:
                    todo[v, y, x] = True
                    count += 1
    return count
