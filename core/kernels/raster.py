"""The per-sample pass of :func:`core.geometry.rasterize_lines` in one compiled loop (CPU).

The torch path forms every (lines, L) sample quantity as a tensor of its own (~20 float64
passes over 450,000 samples per batch of 500 u1s in 4 views); the loop computes each sample
once, with the same float64 operations in the same order (no fused multiply-adds): the same
numbers bit for bit (tested). ~10x faster for stage 3's rasters.

Compiled with numba on first use (cached on disk afterwards).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["line_samples"]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def line_samples(
    x_major: np.ndarray,
    start: np.ndarray,
    stop: np.ndarray,
    ok: np.ndarray,
    num_coef: np.ndarray,
    c: np.ndarray,
    den: np.ndarray,
    size_minor: np.ndarray,
    width: int,
    margin: float,
    uv: np.ndarray,
    pix: np.ndarray,
    flat: np.ndarray,
    valid: np.ndarray,
) -> None:
    """The L samples of each of M lines along its major axis.

    Args (per line, (M,)): ``x_major`` bool; ``start``, ``stop`` the first and last major
        coordinate inside the image; ``ok`` the line meets the image; the minor coordinate is
        ``-(num_coef * major + c) / den`` clamped to ``[-margin, size_minor + margin]``
        (float64); a sample counts only where it rounds to a pixel in ``[0, size_minor]``.
        width: image width W (for the flat index).
        margin: 0 (extent ``centres``) or inf (``rounded``: no clamp).
        uv: (M, L, 2) float64, pix: (M, L, 2) int64, flat: (M, L) int64, valid: (M, L) bool
            outputs (see :class:`core.geometry.LineRaster`).
    """
    M, L = flat.shape
    lo = -margin if margin > 0.0 else 0.0
    for m in range(M):
        for k in range(L):
            major = start[m] + np.float64(k)
            v = ok[m] and major <= stop[m]
            minor = -(num_coef[m] * major + c[m]) / den[m]
            minor = min(max(minor, lo), size_minor[m] + margin)
            rmin = np.rint(minor)
            v = v and rmin >= 0.0 and rmin <= size_minor[m]
            if not v:
                major = 0.0
                minor = 0.0
            x = major if x_major[m] else minor
            y = minor if x_major[m] else major
            px = np.int64(np.rint(x))
            py = np.int64(np.rint(y))
            uv[m, k, 0] = x
            uv[m, k, 1] = y
            pix[m, k, 0] = px
            pix[m, k, 1] = py
            flat[m, k] = py * width + px
            valid[m, k] = v
