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

import numba
import numpy as np

__all__ = ["corr_sums", "splat_indices"]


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
