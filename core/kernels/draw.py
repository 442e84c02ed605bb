"""Inverse-CDF draws of the samplers in compiled loops (CPU): stage 3's u2s along the epipolar
lines (:func:`line_draws`), the second level of the single-view sampler
(:func:`two_level_draws`) and its pixel marginal's logsumexps (:func:`lse_gaps`).

- :func:`core.estimator.single_view.sample_rows_two_level` draws a surface sample per draw from
  ``p(c | row) ∝ exp(scale * q_row · k_c)`` over N samples in two levels: the cumulative
  block sums per row (computed once per distinct row, in torch), then per draw the block and
  the key within it. Its torch path gathers a (draws, block, E) tensor of keys per chunk of
  draws (6 MB per 1,024 draws) and runs ~15 passes over (draws, block) tensors; the loop
  reads the block's keys in place (channels first, so that the products vectorise over the
  block): 0.06 against 0.42 s for 80,000 draws over 70,000 samples (one CPU thread).
- Stage 3 (:func:`core.estimator.sampling.draw_batch`) gathers the queries of every line pixel
  ((B, V, L, E), 30 MB per batch of 500 u1s), forms (B, C, V, L) logits and samples them
  with :func:`core.estimator.sampling.sample_inverse_cdf`; the loop forms each row's logits in place
  and draws from it: 0.2 against 0.45 s for the 5,000 u1s of an estimate.

Both compute what their torch paths compute, in float32 and float64 as they do, but round
differently (products and sums in another order, fused multiply-adds, and :func:`_exp32`
for ``exp``): a draw whose uniform lies within a rounding of an entry's border can take the
neighbouring entry (none of 320,000 single-view draws of 4 real estimates did; 3 of 250,000
u2 draws of 2). Tests compare the paths and the draws' frequencies with the distributions.

Compiled with numba on first use (cached on disk afterwards).
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic


@intrinsic
def _bits_to_float32(typingctx, x):
    """An int32's bits as a float32 (LLVM bitcast)."""
    sig = types.float32(types.int32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return sig, codegen


_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_P = tuple(
    np.float32(c)
    for c in (
        1.9875691500e-4,
        1.3981999507e-3,
        8.3334519073e-3,
        4.1665795894e-2,
        1.6666665459e-1,
        5.0000001201e-1,
    )
)


@numba.njit(inline="always", fastmath={"contract"})
def _exp32(x):
    """``exp`` of a float32 in [-87, 88] (the loops' arguments: clamped at the exponent
    floor, shifted by at most ~60), within 2 ulp (tested): Cody-Waite reduction by ln 2, a
    degree-7 polynomial (Cephes' coefficients) and the power of two built in the exponent
    bits. Unlike libm's ``expf`` (a call), LLVM inlines and vectorises it: the loops ~1.7x
    faster."""
    n = np.floor(x * _LOG2E + np.float32(0.5))
    r = x - n * _LN2_HI
    r = r - n * _LN2_LO
    p = ((((_P[0] * r + _P[1]) * r + _P[2]) * r + _P[3]) * r + _P[4]) * r + _P[5]
    p = p * (r * r) + r + np.float32(1.0)
    return p * _bits_to_float32((np.int32(n) + np.int32(127)) << np.int32(23))


__all__ = ["line_draws", "lse_gaps", "two_level_draws"]


@numba.njit(inline="always", error_model="numpy")
def _count_at_most(cdf, target):
    """The number of entries of the ascending ``cdf`` (n,) that are <= ``target`` (numpy's
    ``searchsorted(side="right")``), by bisection."""
    lo, hi = 0, cdf.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if cdf[mid] <= target:
            lo = mid + 1
        else:
            hi = mid
    return lo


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
            lower clamp (:data:`core.kernels.numerics.EXP_FLOOR`).
        out: (D,) int64 output, the drawn key indices in [0, N).
    """
    nb, E, block = key_blocks.shape
    sc = np.float32(scale)
    lo_clamp = np.float32(floor)
    p = np.empty(block, np.float32)
    for d in range(row.shape[0]):
        r = row[d]
        target = u[d] * block_cdf[r, nb - 1]
        j = min(_count_at_most(block_cdf[r], target), nb - 1)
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
            v = _exp32(max(x - m, lo_clamp)) if j * block + i < n_keys else np.float32(0.0)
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


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "reassoc"})
def line_draws(
    queries: np.ndarray,
    base: np.ndarray,
    keys: np.ndarray,
    c_idx: np.ndarray,
    flat: np.ndarray,
    valid: np.ndarray,
    u: np.ndarray,
    block: int,
    floor: float,
    out: np.ndarray,
    ok: np.ndarray,
) -> None:
    """Stage 3's draws: per (u1, c), K raster samples from ``p(u2 | u1, c)`` along the epipolar
    lines of all views, by the two-level inverse CDF of
    :func:`core.estimator.sampling.sample_inverse_cdf`
    over the (V x L) line samples (blocks of ``block``, ``floor`` the exponent's clamp).

    The logits ``u2_base(u2) + q_u2 · k_c``
    (:func:`~core.estimator.sampling.u2_logits`; -inf where the
    raster sample is invalid or below the mask floor) are formed in place, each line pixel's
    query read once for the C samples of its u1.

    Args:
        queries: (V, S, E) float32; base: (V, S) float32 ``u2_base``; keys: (N, E) float32.
        c_idx: (B, C) int64 samples of each u1.
        flat: (B, V, L) int64 raster pixels (flat); valid: (B, V, L) bool.
        u: (B, C, K) float64 uniforms.
        out: (B, C, K) int64 output, the drawn index ``v * L + l`` into the raster;
            ok: (B, C) bool output, False where no line sample is possible (then every index
            is ``V L - 1``, as the torch path gives).
    """
    B, V, L = flat.shape
    C, E = c_idx.shape[1], keys.shape[1]
    n = V * L
    nb = (n + block - 1) // block
    lg = np.empty((C, n), np.float32)
    cb = np.empty(nb, np.float32)
    kc = np.empty((C, E), np.float32)
    minus_inf = np.float32(-np.inf)
    lo_clamp = np.float32(floor)
    for b in range(B):
        for ci in range(C):
            for e in range(E):
                kc[ci, e] = keys[c_idx[b, ci], e]
        for v in range(V):
            for i in range(L):
                j = v * L + i
                f = flat[b, v, i]
                x0 = base[v, f]
                if not valid[b, v, i] or x0 == minus_inf:
                    for ci in range(C):
                        lg[ci, j] = minus_inf
                    continue
                for ci in range(C):
                    d = np.float32(0.0)
                    for e in range(E):
                        d += queries[v, f, e] * kc[ci, e]
                    lg[ci, j] = x0 + d
        for ci in range(C):
            row = lg[ci]
            m = minus_inf
            for j in range(n):
                m = max(m, row[j])
            ok[b, ci] = m > minus_inf
            shift = m if m > minus_inf else np.float32(0.0)
            _draw_row(row, shift, u[b, ci], block, lo_clamp, cb, out[b, ci])


@numba.njit(inline="always", fastmath={"contract", "reassoc"}, error_model="numpy")
def _draw_row(row, shift, u, block, lo_clamp, cb, out):
    """K draws (``u``: (K,) float64) from ``p_j ∝ exp(max(row_j - shift, lo_clamp))`` (0 for
    -inf) over a row of n logits, into ``out`` (K,) int64: the block (of ``block`` entries)
    by the cumulative block sums (``cb``: (nb,) float32 scratch), the entry by the block's
    cumulative sums, as :func:`core.estimator.sampling.sample_inverse_cdf` (a row of zeros gives
    n - 1)."""
    n = row.shape[0]
    nb = (n + block - 1) // block
    minus_inf = np.float32(-np.inf)
    acc = 0.0  # cumulative block sums, float64 accumulation of float32 values
    for k in range(nb):
        s = np.float32(0.0)
        for j in range(k * block, min((k + 1) * block, n)):
            x = row[j]
            s += np.float32(0.0) if x == minus_inf else _exp32(max(x - shift, lo_clamp))
        acc += np.float64(s)
        cb[k] = np.float32(acc)
    for t in range(u.shape[0]):
        target = np.float32(u[t] * np.float64(cb[nb - 1]))
        jb = min(_count_at_most(cb[:nb], target), nb - 1)
        rest = target - (cb[jb - 1] if jb > 0 else np.float32(0.0))
        inner = 0.0
        k_in = block - 1
        for i in range(block):  # entries past the end weigh nothing
            j = jb * block + i
            if j < n:
                x = row[j]
                inner += 0.0 if x == minus_inf else np.float64(_exp32(max(x - shift, lo_clamp)))
            if np.float32(inner) > rest:
                k_in = i
                break
        out[t] = min(jb * block + k_in, n - 1)


SUM_CHUNK = 1024
"""Keys per float32 partial sum of :func:`lse_gaps` (then summed in float64): one float32 sum
over 70,000 keys was 2.5e-5 from float64, chunks of 1,024 1.8e-6 (torch's sum 7.6e-6), ~7 %
slower."""


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "reassoc"})
def lse_gaps(
    q: np.ndarray,
    keys_t: np.ndarray,
    alpha: float,
    floor: float,
    start: int,
    stop: int,
    out: np.ndarray,
) -> None:
    """Per row ``LSE_c(alpha q · k_c) - alpha LSE_c(q · k_c)`` (the single-view sampler's
    pixel marginal, :func:`core.estimator.single_view.pixel_log_weights`) for the rows
    ``start`` to ``stop - 1``, without a (rows x N) table: each row's N products into a scratch
    row (L2-sized), its max, then both sums of exponentials in one pass (float32 sums of
    :data:`SUM_CHUNK` keys, added in float64).

    Args:
        q: (P, E) float32 row vectors; keys_t: (E, N) float32, the keys channels first (the
            products vectorise over the keys).
        alpha: the exponent's factor (applied in float32, as the torch path).
        floor: the shifted exponents' lower clamp (:data:`core.kernels.numerics.EXP_FLOOR`).
        out: (P,) float64 output.
    """
    E, N = keys_t.shape
    a32 = np.float32(alpha)
    lo_clamp = np.float32(floor)
    d = np.empty(N, np.float32)
    for r in range(start, stop):
        for i in range(N):
            d[i] = np.float32(0.0)
        for e in range(E):
            qe = q[r, e]
            for i in range(N):
                d[i] += qe * keys_t[e, i]
        m = np.float32(-np.inf)
        for i in range(N):
            m = max(m, d[i])
        am = a32 * m
        s1 = 0.0  # float64 sums of float32 sums over chunks of keys
        s2 = 0.0
        for c in range(0, N, SUM_CHUNK):
            t1 = np.float32(0.0)
            t2 = np.float32(0.0)
            for i in range(c, min(c + SUM_CHUNK, N)):
                t1 += _exp32(max(a32 * d[i] - am, lo_clamp))
                t2 += _exp32(max(d[i] - m, lo_clamp))
            s1 += np.float64(t1)
            s2 += np.float64(t2)
        out[r] = (np.float64(am) + np.log(s1)) - alpha * (np.float64(m) + np.log(s2))
