"""Stage 5's rendering and correspondence sums in compiled passes (CPU, float32 like torch's).

Two loops that the torch path (:func:`core.estimator.splat.splat_visible` and
:func:`core.estimator.scoring.corr_scores`) runs as batched tensor passes:

- :func:`splat_indices`: per hypothesis, every surface sample is projected and written to
  the pixel ``floor(u + 0.5)`` that contains it, the nearest (smallest camera z, ties to the
  lower index) winning: per hypothesis a vectorised projection pass over the samples and a
  branch-free scatter pass into a z-buffer of ``s * s`` packed (depth, index) words that
  stays in the L1/L2 cache, instead of ~15 passes over (poses x samples) tensors;
- :func:`corr_sums`: per hypothesis, the sum over its rendered pixels ``u`` of
  ``P(u, c_u) = max over the 3 x 3 neighbours u' of q_u' · k_c - lse_u'``.

The arithmetic is float32 as in the torch path, but sums run in another order (and may be
contracted to fused multiply-adds), so a sample within a float32 rounding of a pixel border
can land in the other pixel, and sums differ in their last bits. Compiled with numba on
first use (cached on disk afterwards).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

__all__ = [
    "SplatClusters",
    "corr_sums",
    "splat_clusters",
    "splat_indices",
    "splat_indices_culled",
]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def splat_indices(pts: np.ndarray, M: np.ndarray, size: int, near: float, out: np.ndarray) -> None:
    """Visible surface sample per pixel of ``size x size`` images, one per pose.

    Per pose, a projection pass over the samples (32-bit lanes, branch-free, so that it runs
    in SIMD) gives each sample its pixel and depth; a scatter pass keeps per pixel the
    minimum of ``(depth bits << 32) | index``: positive float32 depths order as their bit
    patterns, so this is the nearest sample, ties to the lower index, with a ``min`` instead
    of a data-dependent branch (2.4x faster than comparing depths, the same pixels); samples
    not drawn go to a spare slot.

    Args:
        pts: (3, N) float32 surface samples, object frame (mm), one row per coordinate.
        M: (B, 3, 4) float32 ``K' [R | t]`` per pose: the intrinsics (top-left pixel centre at
            (0, 0)) with 0.5 added to the principal point, times ``cam_T_obj[:3]``, so that
            ``floor`` of the projection is the pixel.
        size: image side s.
        near: samples with camera z <= near (mm, >= 0) are not drawn.
        out: (B, s * s) int32 output: the index of the visible sample, -1 where none.
    """
    B = M.shape[0]
    N = pts.shape[1]
    S = size * size
    zbuf = np.empty(S + 1, dtype=np.uint64)  # slot S: the samples not drawn
    pix = np.empty(N, dtype=np.int32)  # per sample: its pixel, or S
    depth = np.empty(N, dtype=np.float32)
    bits = depth.view(np.uint32)
    empty = np.uint64(0xFFFFFFFFFFFFFFFF)
    low = np.uint64(0xFFFFFFFF)
    near32 = np.float32(max(near, 0.0))
    side = np.float32(size)
    zero = np.float32(0.0)
    for b in range(B):
        m00, m01, m02, m03 = M[b, 0, 0], M[b, 0, 1], M[b, 0, 2], M[b, 0, 3]
        m10, m11, m12, m13 = M[b, 1, 0], M[b, 1, 1], M[b, 1, 2], M[b, 1, 3]
        m20, m21, m22, m23 = M[b, 2, 0], M[b, 2, 1], M[b, 2, 2], M[b, 2, 3]
        for n in range(N):
            x, y, z = pts[0, n], pts[1, n], pts[2, n]
            w = m20 * x + m21 * y + m22 * z + m23
            u = (m00 * x + m01 * y + m02 * z + m03) / w
            v = (m10 * x + m11 * y + m12 * z + m13) / w
            ok = (w > near32) & (u >= zero) & (u < side) & (v >= zero) & (v < side)
            iu = np.int32(u) if ok else np.int32(0)
            iv = np.int32(v) if ok else np.int32(0)
            pix[n] = iv * size + iu if ok else S
            depth[n] = w
        zbuf[:] = empty
        for n in range(N):
            p = pix[n]
            key = (np.uint64(bits[n]) << np.uint64(32)) | np.uint64(n)
            old = zbuf[p]
            zbuf[p] = key if key < old else old
        for p in range(S):
            key = zbuf[p]
            out[b, p] = np.int32(key & low) if key != empty else np.int32(-1)


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})
def corr_sums(
    idx: np.ndarray, q: np.ndarray, lse: np.ndarray, keys: np.ndarray, nbr: np.ndarray
) -> np.ndarray:
    """Per hypothesis, the sum over rendered pixels of the 3 x 3-pooled ``log p(c_u | u')``.

    Args:
        idx: (b, S) int32 visible sample per pixel (S = s * s), -1 where none.
        q: (S, E) float32 low-resolution queries.
        lse: (S,) float32 ``logsumexp_j(q_u · k_j)``, filled at every neighbour of every
            rendered pixel.
        keys: (N, E) float32.
        nbr: (S, 9) int64 3 x 3 neighbourhoods, ``S`` where off the image (skipped).

    Returns:
        (b,) float64 sums (float32 terms).
    """
    b, S = idx.shape
    E = q.shape[1]
    out = np.zeros(b, dtype=np.float64)
    for h in range(b):
        total = 0.0
        for p in range(S):
            c = idx[h, p]
            if c < 0:
                continue
            best = np.float32(-np.inf)
            for j in range(9):
                nb = nbr[p, j]
                if nb == S:
                    continue
                d = -lse[nb]
                for e in range(E):
                    d += q[nb, e] * keys[c, e]
                if d > best:
                    best = d
            total += best
        out[h] = total
    return out


class SplatClusters(NamedTuple):
    """Surface samples grouped into spatial clusters for :func:`splat_indices_culled`.

    Attributes:
        pts: (3, N) float32 the samples (object frame, mm), clusters contiguous.
        index: (N,) int32 each sorted sample's index among the given samples.
        start: (C + 1,) int32 cluster ``c`` holds sorted samples ``start[c]:start[c + 1]``.
        box: (C, 8, 3) float32 the corners of each cluster's axis-aligned bounding box.
        dirs: (D, 3) float32 unit directions; ``orders``: (D, C) int32 the clusters by
            increasing ``dirs[d] · centre`` (front to back for a camera looking along
            ``dirs[d]``).
    """

    pts: np.ndarray
    index: np.ndarray
    start: np.ndarray
    box: np.ndarray
    dirs: np.ndarray
    orders: np.ndarray


def splat_clusters(points: np.ndarray, per_cluster: int = 64, n_dirs: int = 64) -> SplatClusters:
    """Group ``points`` (N, 3) float32 (mm) into the cells of a cubic grid sized so that the
    non-empty cells hold about ``per_cluster`` points each (the grid is refined once from a
    first count), sorted by cell; ``n_dirs`` directions on a Fibonacci sphere get the clusters'
    front-to-back orders. Deterministic (no randomness)."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    lo, hi = pts.min(0), pts.max(0)
    extent = float(max((hi - lo).max(), 1e-6))
    want = max(1.0, len(pts) / per_cluster)

    def cells(g: int) -> np.ndarray:
        c = np.minimum(((pts - lo) * (g / extent)).astype(np.int64), g - 1)
        return (c[:, 0] * g + c[:, 1]) * g + c[:, 2]

    g = 16
    for _ in range(2):  # non-empty cells of a surface grow with g^2
        n_cells = len(np.unique(cells(g)))
        g = int(np.clip(round(g * math.sqrt(want / max(n_cells, 1))), 1, 1024))
    cell = cells(g)
    order = np.argsort(cell, kind="stable").astype(np.int32)
    sorted_cells = cell[order]
    first = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
    start = np.r_[first, len(pts)].astype(np.int32)
    sp = pts[order]
    bmin, bmax = np.minimum.reduceat(sp, first), np.maximum.reduceat(sp, first)
    corner = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    box = np.where(corner[None], bmax[:, None], bmin[:, None]).astype(np.float32)  # (C, 8, 3)
    k = np.arange(n_dirs) + 0.5
    z = 1.0 - 2.0 * k / n_dirs
    phi = math.pi * (1.0 + math.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    dirs = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1).astype(np.float32)
    centre = 0.5 * (bmin + bmax)
    orders = np.argsort(dirs @ centre.T, axis=1, kind="stable").astype(np.int32)
    return SplatClusters(np.ascontiguousarray(sp.T), order, start, box, dirs, orders)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def splat_indices_culled(
    pts: np.ndarray,
    index: np.ndarray,
    start: np.ndarray,
    box: np.ndarray,
    dirs: np.ndarray,
    orders: np.ndarray,
    M: np.ndarray,
    size: int,
    near: float,
    out: np.ndarray,
) -> None:
    """:func:`splat_indices` with the clusters a pose's z-buffer already hides skipped.

    The arguments are :class:`SplatClusters`' fields, then those of :func:`splat_indices`.
    Per pose the clusters are drawn front to back (the order of the direction nearest the
    camera's optical axis in the object frame). Before a cluster is drawn, its bounding box's
    8 corners are projected: every sample of the cluster lies in their convex hull and no
    nearer than their least depth, so if every pixel of the hull's bounding rectangle (one
    pixel wider on each side, for rounding) already holds a sample nearer than that depth
    (less a margin of 1e-4 relative + 1e-3 mm for float32 rounding), no sample of the cluster
    can change the z-buffer and the cluster is skipped; so is a cluster whose rectangle lies
    off the image. A box with a corner at or before ``near`` is always drawn. Each drawn
    sample is the same float32 projection with the same (depth bits, index) word as in
    :func:`splat_indices`, and a z-buffer word only ever decreases, so the output is the
    same bit for bit.
    """
    B = M.shape[0]
    N = pts.shape[1]
    C = start.shape[0] - 1
    D = dirs.shape[0]
    S = size * size
    zbuf = np.empty(S + 1, dtype=np.uint64)
    pix = np.empty(N, dtype=np.int32)
    depth = np.empty(N, dtype=np.float32)
    bits = depth.view(np.uint32)
    rect = np.empty((C, 4), dtype=np.int32)  # x0, x1, y0, y1; x0 = -1: draw untested
    limit = np.empty(C, dtype=np.float32)
    limit_bits = limit.view(np.uint32)
    empty = np.uint64(0xFFFFFFFFFFFFFFFF)
    low = np.uint64(0xFFFFFFFF)
    near32 = np.float32(max(near, 0.0))
    side = np.float32(size)
    zero = np.float32(0.0)
    big = np.float32(1e6)
    inf32 = np.float32(np.inf)
    for b in range(B):
        m00, m01, m02, m03 = M[b, 0, 0], M[b, 0, 1], M[b, 0, 2], M[b, 0, 3]
        m10, m11, m12, m13 = M[b, 1, 0], M[b, 1, 1], M[b, 1, 2], M[b, 1, 3]
        m20, m21, m22, m23 = M[b, 2, 0], M[b, 2, 1], M[b, 2, 2], M[b, 2, 3]
        for n in range(N):  # every sample's pixel and depth, as splat_indices computes them
            x, y, z = pts[0, n], pts[1, n], pts[2, n]
            w = m20 * x + m21 * y + m22 * z + m23
            u = (m00 * x + m01 * y + m02 * z + m03) / w
            v = (m10 * x + m11 * y + m12 * z + m13) / w
            ok = (w > near32) & (u >= zero) & (u < side) & (v >= zero) & (v < side)
            iu = np.int32(u) if ok else np.int32(0)
            iv = np.int32(v) if ok else np.int32(0)
            pix[n] = iv * size + iu if ok else S
            depth[n] = w
        for c in range(C):  # each cluster's rectangle and depth bound
            wmin, umin, umax, vmin, vmax = inf32, inf32, -inf32, inf32, -inf32
            finite = True
            for i in range(8):
                x, y, z = box[c, i, 0], box[c, i, 1], box[c, i, 2]
                w = m20 * x + m21 * y + m22 * z + m23
                u = (m00 * x + m01 * y + m02 * z + m03) / w
                v = (m10 * x + m11 * y + m12 * z + m13) / w
                finite &= (w == w) & (u == u) & (v == v)  # NaN: never testable
                wmin, umin, umax = min(wmin, w), min(umin, u), max(umax, u)
                vmin, vmax = min(vmin, v), max(vmax, v)
            testable = finite & (wmin > near32) & (umin > -big) & (umax < big)
            testable &= (vmin > -big) & (vmax < big)
            if testable:
                rect[c, 0] = max(np.int32(np.floor(umin)) - 1, 0)
                rect[c, 1] = min(np.int32(np.floor(umax)) + 1, size - 1)
                rect[c, 2] = max(np.int32(np.floor(vmin)) - 1, 0)
                rect[c, 3] = min(np.int32(np.floor(vmax)) + 1, size - 1)
            else:
                rect[c, 0] = -1
            limit[c] = wmin - (np.float32(1e-4) * wmin + np.float32(1e-3))
        best, best_dot = 0, -inf32
        for d in range(D):
            dot = dirs[d, 0] * m20 + dirs[d, 1] * m21 + dirs[d, 2] * m22
            if dot > best_dot:
                best, best_dot = d, dot
        zbuf[:] = empty
        for k in range(C):
            c = orders[best, k]
            x0, x1, y0, y1 = rect[c, 0], rect[c, 1], rect[c, 2], rect[c, 3]
            if x0 >= 0:
                if x0 > x1 or y0 > y1:
                    continue  # off the image
                hidden = limit[c] > zero
                lim = np.uint64(limit_bits[c])
                for py in range(y0, y1 + 1):
                    row = py * size
                    for px in range(x0, x1 + 1):
                        hidden &= (zbuf[row + px] >> np.uint64(32)) < lim
                if hidden:
                    continue
            for n in range(start[c], start[c + 1]):
                p = pix[n]
                key = (np.uint64(bits[n]) << np.uint64(32)) | np.uint64(index[n])
                old = zbuf[p]
                zbuf[p] = key if key < old else old
        for p in range(S):
            key = zbuf[p]
            out[b, p] = np.int32(key & low) if key != empty else np.int32(-1)
