"""Stages 1-3: u1 from the masks, c from p(c | u1), u2 along the epipolar lines, triangulation.

All draws use inverse-CDF sampling with uniforms drawn up front (``Uniforms``), so
one draw can be recomputed on demand, alone, with exactly the run's results
(:meth:`core.estimator.estimate.Run.draw`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from core.estimator.problem import Problem, bounded_rows, max_norm
from core.geometry import (
    LineRaster,
    clip_lines_to_image,
    epipolar_lines,
    pixel_rays,
    rasterize_lines,
    triangulate_rays,
)
from core.kernels.blas import einsum, matmul
from core.kernels.draw import line_draws
from core.kernels.numerics import EXP_FLOOR, exp_shifted
from core.kernels.parallel import map_blocks, run_rows


@dataclass
class Uniforms:
    """Uniform random numbers of every draw of stages 2-3.

    Attributes:
        c: (M, C) for the C object points of each u1; ``u2``: (M, C, K) for the u2s.
    """

    c: torch.Tensor
    u2: torch.Tensor

    @staticmethod
    def draw(M: int, C: int, K: int, generator: torch.Generator, device) -> Uniforms:
        c = torch.rand(M, C, generator=generator, dtype=torch.float64)
        u2 = torch.rand(M, C, K, generator=generator, dtype=torch.float64)
        return Uniforms(c.to(device), u2.to(device))


CDF_BLOCK = 128
"""Entries per block of the two-level inverse CDF (:func:`sample_inverse_cdf`)."""


def sample_inverse_cdf(
    logits: torch.Tensor,
    u: torch.Tensor,
    block: int = CDF_BLOCK,
    finite: bool = False,
    bounded: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw indices from categorical distributions given by unnormalised log-probabilities.

    Inverse-CDF sampling in two levels (sums of blocks of ``block`` entries, then the
    entries of the chosen block), which vectorises well and keeps cumulative sums short;
    with at least as many draws per row as entries (the single-view pixels: 80,000 draws
    from 5,476), one cumulative sum per row and a binary search per draw instead (the
    same draws up to float64 rounding of the sums, 40x faster there).

    Args:
        logits: (B, n) log-probabilities up to a constant; -inf = excluded (probability 0).
        u: (B, k) uniforms in [0, 1).
        finite: the caller guarantees no -inf entries (skips the exact-zero pass).
        bounded: (B,) bool, with ``finite``: rows whose logits the caller bounds by
            :data:`~core.estimator.problem.DIRECT_BOUND` in absolute value, exponentiated without
            the
            shift by their max (the same distribution; a row's draws do not depend on the
            other rows; all rows bounded: three passes fewer).

    Returns:
        idx (B, k) int64 and valid (B,) bool (False where every entry is excluded).
    """
    B, n = logits.shape
    k = u.shape[1]
    block = min(block, n)
    if finite and bounded is not None and bool(bounded.all()):
        p, valid = logits.exp(), torch.ones(B, dtype=torch.bool, device=logits.device)
    else:
        p, m = exp_shifted(logits, dim=-1, exact_zeros=not finite, unshifted=bounded)
        valid = torch.isfinite(m[:, 0])
    if k >= n:  # many draws: the whole CDF once per row
        cdf = torch.cumsum(p.to(torch.float64), dim=-1)  # (B, n)
        target = u.to(torch.float64) * cdf[:, -1:]
        return torch.searchsorted(cdf, target, right=True).clamp_max(n - 1), valid
    nb, tail = -(-n // block), n % block
    sums = p.unfold(1, block, block).sum(-1)  # (B, n // block): full blocks, no copy
    if tail:
        sums = torch.cat([sums, p[:, n - tail :].sum(-1, keepdim=True)], dim=1)
    cb = torch.cumsum(sums, dim=-1)  # (B, nb)
    target = (u * cb[:, -1:]).to(cb.dtype)
    j = torch.searchsorted(cb, target, right=True).clamp_max(nb - 1)  # (B, k) block
    before = torch.where(j > 0, torch.gather(cb, 1, (j - 1).clamp_min(0)), 0.0)
    rest = (target - before)[..., None]  # (B, k, 1)
    cols = j[..., None] * block + torch.arange(block, device=p.device)  # (B, k, block)
    entries = torch.gather(p, 1, cols.clamp_max(n - 1).view(B, k * block)).view(B, k, block)
    if tail:
        entries = entries.masked_fill(cols >= n, 0.0)  # past the end of the last block
    inner = torch.cumsum(entries, dim=-1)  # (B, k, block)
    i = torch.searchsorted(inner, rest, right=True)[..., 0].clamp_max(block - 1)
    return (j * block + i).clamp_max(n - 1), valid


def sample_u1(problem: Problem, n: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Stage 1: ``n`` pixels over all views with probability ∝ sigmoid(mask logit).

    Returns:
        view (n,) int64 and pix (n, 2) int64 (x, y), on the problem's device.
    """
    probs = torch.sigmoid(problem.mask_logits).reshape(-1).to("cpu", torch.float64)
    flat = torch.multinomial(probs, n, replacement=True, generator=generator)
    r2 = problem.r * problem.r
    view, rest = flat // r2, flat % r2
    pix = torch.stack([rest % problem.r, rest // problem.r], dim=-1)
    return view.to(problem.device), pix.to(problem.device)


def u1_queries(problem: Problem, view: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """(B, E) queries of pixels ``pix`` (B, 2) (x, y) of views ``view`` (B,)."""
    return problem.queries[view, pix[:, 1] * problem.r + pix[:, 0]]


def c_logits(problem: Problem, view: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """log p(c | u1) up to a constant for every surface sample: (B, N) = q_u1 · k."""
    return matmul(u1_queries(problem, view, pix), problem.keys.T)


C_ROWS_CPU = 16
"""u1s whose (N,) distributions :func:`sample_c` draws from at once on the CPU: 16 x 70,000
float32 logits (4.5 MB) stay in cache through the passes of :func:`sample_inverse_cdf` (a
batch of 500, 140 MB, went to memory and back ~6 times: 2.5-4x slower, the same draws; 4, 8
and 64 rows were measured too)."""


def sample_c(
    problem: Problem, view: torch.Tensor, pix: torch.Tensor, u: torch.Tensor, keep: bool = False
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Stage 2: draw C surface samples per u1 from p(c | u1) with the uniforms ``u`` (B, C).

    Every step is per row, so the rows are drawn in blocks (:data:`C_ROWS_CPU` on the CPU,
    all at once elsewhere) with the same results; rows bounded by
    :data:`~core.estimator.problem.DIRECT_BOUND` are exponentiated without a shift.

    Returns:
        c_idx (B, C) int64 and, with ``keep``, the logits (B, N) (else None).
    """
    rows = C_ROWS_CPU if problem.device.type == "cpu" else max(1, len(view))
    kmax = max_norm(problem.keys)

    def block(s: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        q = u1_queries(problem, view[s : s + rows], pix[s : s + rows])
        lg = matmul(q, problem.keys.T)  # c_logits
        bounded = bounded_rows(q, problem.keys, kmax=kmax)
        drawn = sample_inverse_cdf(lg, u[s : s + rows], finite=True, bounded=bounded)[0]
        return drawn, lg if keep else None

    # blocks on the process's threads (CUDA: one block, here)
    done = map_blocks(block, range(0, len(view), rows), cpu=problem.device.type == "cpu")
    idx, logs = [d[0] for d in done], [d[1] for d in done]
    if not idx:  # no u1s
        empty = torch.empty(0, u.shape[1], dtype=torch.int64, device=problem.device)
        return empty, problem.keys.new_empty(0, problem.N) if keep else None
    return torch.cat(idx), torch.cat(logs) if keep else None


def epipolar_raster(problem: Problem, view: torch.Tensor, uv: torch.Tensor) -> LineRaster:
    """The epipolar lines of pixels ``uv`` (B, 2) of views ``view`` (B,) in every view.

    Returns a raster of shape (B, V, L); the own view is marked invalid. Its samples are those
    of ``problem.raster_extent`` (``rounded``: the reference's, whose rounded pixel is inside
    the crop; ``centres``: inside the pixel-centre box).
    """
    F = problem.F[view].to(torch.float64)  # (B, V, 3, 3)
    lines = epipolar_lines(F, uv.to(torch.float64)[:, None, None, :].expand(-1, problem.V, 1, 2))
    raster = rasterize_lines(lines[:, :, 0], problem.r, problem.r, extent=problem.raster_extent)
    own = torch.arange(problem.V, device=problem.device)[None] == view[:, None]  # (B, V)
    return raster._replace(valid=raster.valid & ~own[..., None])


def u2_logits(problem: Problem, raster: LineRaster, c_idx: torch.Tensor) -> torch.Tensor:
    """log p(u2 | u1, c) up to a constant along the lines: (B, C, V, L); -inf where excluded.

    ``log sigmoid(mask(u2)) + q_u2 · k_c - logsumexp_j(q_u2 · k_j)``; raster samples outside
    the crop, on the own view, or below the mask floor get -inf. (The reference meant to
    exclude the out-of-crop samples too, but its ``line_data[~mask][..., -1] = -inf`` writes
    to a copy: there they are drawn with pixel (0, 0)'s values. A bug, fixed here.)
    """
    B, V, L = raster.valid.shape
    r2 = problem.r * problem.r
    at = (raster.flat + torch.arange(V, device=problem.device)[:, None] * r2).view(-1)  # (B*V*L,)
    q = problem.queries.view(V * r2, -1).index_select(0, at).view(B, V, L, -1)  # (B, V, L, E)
    base = problem.u2_base.view(-1).index_select(0, at).view(B, V, L)
    kc = problem.keys[c_idx]  # (B, C, E)
    logits = base[:, None] + einsum("bvle,bce->bcvl", q, kc)
    return logits.masked_fill(~raster.valid[:, None], float("-inf"))


@dataclass
class DrawBatch:
    """Stages 2-3 for B u1s (C object points each, K u2s per c).

    Attributes:
        view, pix: (B,), (B, 2) the u1s; ``c_idx``: (B, C).
        view2: (B, C, K); ``uv2``: (B, C, K, 2) float crop pixels on the line.
        x: (B, C, K, 3) float64 world mm; ``valid``: (B, C, K) bool.
        o1, d1: (B, 3) ray of u1; ``o2``, ``d2``: (B, C, K, 3) rays of the u2s (world).
        c_log: (B, N) log p(c|u1) (only with ``keep_full``); ``raster``, ``u2_log``:
            (B, V, L) raster and (B, C, V, L) logits (only with ``keep_full``; those of
            :func:`u2_logits`, which the compiled u2 draws form again in their loop, equal up
            to float32 rounding).
    """

    view: torch.Tensor
    pix: torch.Tensor
    c_idx: torch.Tensor
    view2: torch.Tensor
    uv2: torch.Tensor
    x: torch.Tensor
    valid: torch.Tensor
    o1: torch.Tensor
    d1: torch.Tensor
    o2: torch.Tensor
    d2: torch.Tensor
    c_log: torch.Tensor | None = None
    raster: LineRaster | None = None
    u2_log: torch.Tensor | None = None


def draw_batch(
    problem: Problem,
    view: torch.Tensor,
    pix: torch.Tensor,
    u_c: torch.Tensor,
    u_u2: torch.Tensor,
    keep_full: bool = False,
    compiled: bool | None = None,
) -> DrawBatch:
    """Stages 2 and 3 for a batch of u1s with given uniforms (deterministic).

    Args:
        view: (B,) int64; pix: (B, 2) int64 (x, y) crop pixels of u1.
        u_c: (B, C) and u_u2: (B, C, K) uniforms.
        keep_full: keep the full distributions (for the trace and probes; the draws are the
            same with or without).
        compiled: stage 3's draws in one compiled loop (:func:`core.kernels.draw.line_draws`);
            None: on the CPU. Otherwise :func:`u2_logits` and :func:`sample_inverse_cdf`
            (CUDA): the same distribution, the draws equal up to the rounding of the logits
            and their sums (tested).
    """
    B, C, K = u_u2.shape
    if compiled is None:
        compiled = problem.device.type == "cpu"
    c_idx, logits_c = sample_c(problem, view, pix, u_c, keep_full)
    uv1 = pix.to(torch.float64)
    raster = epipolar_raster(problem, view, uv1)
    V, L = raster.valid.shape[1:]
    lg = u2_logits(problem, raster, c_idx) if keep_full or not compiled else None
    if compiled:
        flat_idx = torch.empty(B, C, K, dtype=torch.int64)
        ok = torch.empty(B, C, dtype=torch.bool)
        shared = [t.contiguous().numpy() for t in (problem.queries, problem.u2_base, problem.keys)]
        per_u1 = [t.contiguous().numpy() for t in (c_idx, raster.flat, raster.valid, u_u2)]
        outs = [flat_idx.numpy(), ok.numpy()]

        def draws(a: int, b: int) -> None:  # u1s a to b - 1
            rows = [x[a:b] for x in per_u1]
            line_draws(*shared, *rows, CDF_BLOCK, EXP_FLOOR, *(x[a:b] for x in outs))

        run_rows(B, draws, min_rows=4)  # u1s on the process's threads
    else:
        flat_idx, ok = sample_inverse_cdf(lg.reshape(B * C, V * L), u_u2.reshape(B * C, K))
        flat_idx = flat_idx.reshape(B, C, K)
    view2 = flat_idx // L
    li = flat_idx % L
    bi = torch.arange(B, device=problem.device)[:, None, None].expand(B, C, K)
    uv2 = raster.uv[bi, view2, li]  # (B, C, K, 2)
    valid = ok.reshape(B, C, 1).expand(B, C, K) & raster.valid[bi, view2, li]

    o1, d1 = pixel_rays(problem.K[view], problem.cam_T_world[view], uv1[:, None])
    o1, d1 = o1[:, 0], d1[:, 0]
    o2, d2 = pixel_rays(problem.K[view2], problem.cam_T_world[view2], uv2[..., None, :])
    o2, d2 = o2[..., 0, :], d2[..., 0, :]
    tri = triangulate_rays(o1[:, None, None].expand_as(o2), d1[:, None, None].expand_as(d2), o2, d2)
    valid = valid & tri.valid & (tri.t1 > 0) & (tri.t2 > 0)
    return DrawBatch(
        view=view,
        pix=pix,
        c_idx=c_idx,
        view2=view2,
        uv2=uv2,
        x=tri.x,
        valid=valid,
        o1=o1,
        d1=d1,
        o2=o2,
        d2=d2,
        c_log=logits_c if keep_full else None,
        raster=raster if keep_full else None,
        u2_log=lg if keep_full else None,
    )


def line_segments(problem: Problem, view: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """End points (B, V, 2, 2) of the epipolar lines of u1s inside every crop (NaN if none):
    in the box that stage 3's raster samples (``problem.raster_extent``: the pixels' edges'
    box for ``rounded``, the pixel centres' for ``centres``)."""
    F = problem.F[view].to(torch.float64)
    lines = epipolar_lines(F, uv.to(torch.float64)[:, None, None, :].expand(-1, problem.V, 1, 2))
    margin = 0.5 if problem.raster_extent == "rounded" else 0.0
    p0, p1, ok = clip_lines_to_image(lines[:, :, 0], problem.r, problem.r, margin=margin)
    seg = torch.stack([p0, p1], dim=-2)
    own = torch.arange(problem.V, device=problem.device)[None] == view[:, None]
    return seg.masked_fill((~ok | own)[..., None, None], float("nan"))
