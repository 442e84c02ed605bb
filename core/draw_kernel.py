"""The second level of the single-view sampler's inverse CDF in one compiled loop (CPU).

:func:`core.single_view.sample_rows_two_level` draws a surface sample per draw from
``p(c | row) ∝ exp(scale * q_row · k_c)`` over N samples in two levels: the cumulative block
sums per row (computed once per distinct row, in torch), then per draw the block and the key
within it. The torch path of the second level gathers a (draws, block, E) tensor of keys per
chunk of draws (6 MB per 1,024 draws) and runs ~15 passes over (draws, block) tensors; this
loop reads the block's keys in place (stored channels first, so that the products vectorise
over the block) and searches the cumulative sums per draw. The same arithmetic in float32
and float64 as the torch path, but the products and ``exp`` round differently (sums in
another order, fused multiply-adds, libm's ``expf``): a draw whose uniform lies within a
rounding of an entry's border can take the neighbouring entry (none of 80,000 draws of a
real single-view estimate did). 3x faster than the torch path for 80,000 draws over 70,000
samples (0.14 against 0.42 s, one CPU thread).

Compiled with numba on first use (cached on disk afterwards).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["two_level_draws"]


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def two_level_draws(
    q: np.ndarray,
    key_blocks: np.ndarray,
    shift: np.ndarray,
    block_cdf: np.ndarray,
    row: np.ndarray,
    u: np.ndarray,
    scale: float,
    n_keys: int,
    floor: float,
    out: np.ndarray,
) -> None:
    """One key index per draw, by the inverse CDF of its row's block sums and then of the
    entries of the chosen block.

    Args:
        q: (U, E) float32 row vectors.
        key_blocks: (nb, E, block) float32, the N keys in blocks of ``block``, channels first,
            zero past the N-th key.
        shift: (U,) float32 subtracted from each row's scaled logits before ``exp``.
        block_cdf: (U, nb) float64 cumulative sums of the blocks' ``exp(scale * q · k - shift)``.
        row: (D,) int64 row of each draw; u: (D,) float64 uniforms in [0, 1).
        scale: factor on the logits (applied in float32); n_keys: N; floor: the exponent's
            lower clamp (:data:`core.numerics.EXP_FLOOR`).
        out: (D,) int64 output, the drawn key indices in [0, N).
    """
    nb, E, block = key_blocks.shape
    sc = np.float32(scale)
    lo_clamp = np.float32(floor)
    p = np.empty(block, np.float32)
    for d in range(row.shape[0]):
        r = row[d]
        target = u[d] * block_cdf[r, nb - 1]
        lo, hi = 0, nb  # the number of block sums <= target (searchsorted, right)
        while lo < hi:
            mid = (lo + hi) // 2
            if block_cdf[r, mid] <= target:
                lo = mid + 1
            else:
                hi = mid
        j = min(lo, nb - 1)
        before = block_cdf[r, j - 1] if j > 0 else 0.0
        width = max(block_cdf[r, j] - before, 1e-300)
        frac = min(max((target - before) / width, 0.0), 1.0)
        for i in range(block):
            p[i] = 0.0
        for e in range(E):
            qe = q[r, e]
            for i in range(block):
                p[i] += qe * key_blocks[j, e, i]
        m = shift[r]
        total = 0.0
        for i in range(block):
            x = p[i] * sc if sc != 1.0 else p[i]
            v = math.exp(max(x - m, lo_clamp)) if j * block + i < n_keys else np.float32(0.0)
            p[i] = v
            total += np.float64(v)
        t = frac * total
        c = 0.0
        k = block - 1
        for i in range(block):  # the number of inner cumulative sums <= t, clamped
            c += np.float64(p[i])
            if c > t:
                k = i
                break
        out[d] = min(j * block + k, n_keys - 1)
