"""Stage 5: SurfEmb's pose score averaged over views, computed as the reference computes it.

The reference is ``score_poses`` of the authors' ``pose_est.py`` (EpiSurfEmb and SurfEmb),
called once per view and averaged (``scripts/infer_multiview.py``). Per view, at 1/``d`` of
the crop resolution (d = 3, floor: a 224 px crop gives s = 74):

- mask maps: ``log sigmoid(±logit)`` max-pooled by d (stride d), then each map max-pooled
  again over 3x3 pixels (stride 1, padding 1);
- queries average-pooled by d; ``log p(c | u) = q_u · k_c - logsumexp_j(q_u · k_j)`` over
  **all** N surface samples;
- correspondence map: for every sample c, ``log p(c | u')`` max-pooled over the 3x3 pixels
  u' around u, i.e. ``P(u, c) = max_{u' in 3x3(u)} log p(c | u')``;
- rendering: every surface sample is projected and rounded to a pixel; per pixel the
  nearest sample (smallest camera z) is visible; samples off the image are ignored;
- with ``M̂`` the rendered pixels and ``c_u`` the visible sample at pixel ``u``:
  ``s_M = mean over all s*s pixels of (log_m[u] if u in M̂ else log_not_m[u])``,
  ``s_C = mean over u in M̂ of P(u, c_u)`` (``-inf`` when nothing renders),
  view score ``s_M / log 2 + s_C / log N``; the estimate's score is the mean over views.

How it is computed here without the reference's (s*s, N) tables (5,476 x 70,000 floats per
view): the normaliser ``logsumexp_j`` is computed exactly, over all keys, only at the pixels
that some hypothesis renders or neighbours (the only ones ``P`` ever reads), in place in 1 MB
blocks, and kept per crop in the problem's :class:`~core.estimator.problem.Normalisers` (the
single-view sampling and other estimates of the same crop read it again); ``P(u, c_u)`` is
evaluated per rendered pixel u (:func:`corr_scores`): the 9 neighbours' augmented queries
``[q_u', -lse_u']`` of u are multiplied, in one batched matmul per block of pixels, with the
augmented keys ``[k_c, 1]`` of the samples the hypotheses show at u, and the per-hypothesis
sums are accumulated in float64. The same numbers as the per-pair loop :func:`corr_log_p` to
float32 rounding (nearer a float64 evaluation than that loop summed in float32: 1e-5 against
9e-5 nats per pixel on sample scene 1), for a fraction of the work. On the CPU the rendering
and the pooled sums are compiled loops (:mod:`core.kernels.score`: a z-buffer per hypothesis
that stays in L1, one vectorised projection pass; the 9 neighbour products per rendered pixel),
and the normaliser meets the keys in 4,096-key tiles
(:func:`~core.estimator.problem.logsumexp_subset`); the torch paths remain for
CUDA. Measured (1 thread, one single-view estimate of 5,000 hypotheses x 70,000 samples at
74 x 74): splatting 2.0 s as tensor passes -> 0.68 s compiled, pooled sums 0.69 -> 0.50 s;
the same pixels up to float32 rounding at pixel borders, the same sums up to float32
rounding (tested). Over the 15 sets of sample scene 000001 (all rows) every pose and error
of the eval JSON stayed the same.
Options (see :class:`core.config.EstimatorConfig`): ``score_lse_keys`` > 0
estimates the normaliser from a random subset of keys, ``score_cull_backfaces`` drops
back-facing samples before rendering (both faster, neither the reference's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as Fnn

from core.estimator.problem import Normalisers, Problem
from core.estimator.splat import splat_visible
from core.geometry import scale_intrinsics
from core.kernels.parallel import run_rows
from core.kernels.score import corr_sums, splat_indices


@dataclass
class ScoreMaps:
    """Per-view low-resolution terms of the score.

    Attributes:
        K: (V, 3, 3) float32 intrinsics at low resolution; ``s``: low-res side.
        log_m, log_not_m: (V, s*s) pooled log sigmoid(±mask logit) (d x d, then 3x3).
        q: (V, s*s, E) average-pooled queries (:func:`pooled_queries`).
        lse: V (s*s,) float32 images ``logsumexp_j(q_u · k_j)``; NaN where not computed yet
            (filled on demand by :func:`fill_lse`, for the pixels that scoring reads). Over
            all keys they are the problem's :class:`~core.estimator.problem.Normalisers` images,
            shared
            with other estimates of the same crops.
        nbr: (s*s, 9) int64 the 3x3 neighbourhood of each pixel (row-major, itself at 4),
            ``s*s`` (a padding row) where a neighbour is off the image.
        key_idx: indices of the keys the normaliser is estimated from, or None (all keys).
        cull_backfaces: render without back-facing samples (not the reference).
    """

    K: torch.Tensor
    s: int
    log_m: torch.Tensor
    log_not_m: torch.Tensor
    q: torch.Tensor
    lse: list[torch.Tensor]
    nbr: torch.Tensor
    key_idx: torch.Tensor | None = None
    cull_backfaces: bool = False


def neighbours3x3(s: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(s*s, 9) flat indices of the 3x3 neighbourhood of each pixel of an s x s image.

    Off-image neighbours get ``s*s`` (one past the last pixel: a padding row).
    """
    y, x = torch.meshgrid(torch.arange(s), torch.arange(s), indexing="ij")
    d = torch.tensor([-1, 0, 1])
    ny = y.reshape(-1, 1, 1) + d.reshape(1, 3, 1)  # (s*s, 3, 1)
    nx = x.reshape(-1, 1, 1) + d.reshape(1, 1, 3)  # (s*s, 1, 3)
    inside = (ny >= 0) & (ny < s) & (nx >= 0) & (nx < s)
    flat = torch.where(inside, ny * s + nx, s * s)
    return flat.reshape(s * s, 9).to(device)


def score_maps(
    problem: Problem,
    downsample: int,
    lse_keys: int = 0,
    generator: torch.Generator | None = None,
    cull_backfaces: bool = False,
) -> ScoreMaps:
    """Pool the model outputs to 1/``downsample`` resolution (floor), as the reference does.

    Args:
        downsample: d (3).
        lse_keys: 0 = the normaliser over all keys (reference); otherwise estimated from this
            many random keys (drawn here, once, from ``generator``).
        cull_backfaces: see :class:`ScoreMaps`.
    """
    V, d = problem.V, downsample
    logits = problem.mask_logits[:, None]  # (V, 1, r, r)
    pooled = [
        Fnn.max_pool2d(Fnn.max_pool2d(Fnn.logsigmoid(lg), d), 3, stride=1, padding=1)[:, 0]
        for lg in (logits, -logits)
    ]
    s = pooled[0].shape[-1]
    q_low = pooled_queries(problem, d)
    key_idx = None
    if lse_keys and lse_keys < problem.N:
        key_idx = torch.randperm(problem.N, generator=generator)[:lse_keys].to(problem.device)
        lse = [torch.full((s * s,), math.nan, device=problem.device) for _ in range(V)]
    else:
        lse = [problem.normalisers.image(q_low[v], problem.keys) for v in range(V)]
    return ScoreMaps(
        K=scale_intrinsics(problem.K, 1.0 / d).float(),
        s=s,
        log_m=pooled[0].reshape(V, -1),
        log_not_m=pooled[1].reshape(V, -1),
        q=q_low,
        lse=lse,
        nbr=neighbours3x3(s, problem.device),
        key_idx=key_idx,
        cull_backfaces=cull_backfaces,
    )


def pooled_queries(problem: Problem, downsample: int) -> torch.Tensor:
    """(V, s*s, E) float32 queries average-pooled over ``downsample`` x ``downsample`` pixels
    (floor), as the reference's score and single-view sampling see them (one computation for
    both: the :class:`~core.estimator.problem.Normalisers` find an image by its exact values)."""
    V, r, E = problem.V, problem.r, problem.E
    q = problem.queries.reshape(V, r, r, E).permute(0, 3, 1, 2)
    q_low = Fnn.avg_pool2d(q, downsample)
    s = q_low.shape[-1]
    return q_low.permute(0, 2, 3, 1).reshape(V, s * s, E).contiguous()


def fill_lse(problem: Problem, maps: ScoreMaps, view: int, pixels: torch.Tensor) -> None:
    """Compute ``maps.lse[view]`` at ``pixels`` (flat indices) where it is still NaN."""
    keys, offset = problem.keys, 0.0
    if maps.key_idx is not None:  # estimated from the subset drawn once in score_maps
        keys, offset = keys[maps.key_idx], math.log(problem.N / len(maps.key_idx))
    Normalisers.fill(maps.lse[view], maps.q[view], keys, pixels, offset)


def _dilate3x3(m: torch.Tensor, s: int) -> torch.Tensor:
    """3x3 dilation of a flat (s*s,) bool image."""
    img = m.reshape(1, 1, s, s).float()
    return (Fnn.max_pool2d(img, 3, stride=1, padding=1) > 0).reshape(-1)


def render_low(
    problem: Problem,
    maps: ScoreMaps,
    view: int,
    cam_T_obj: torch.Tensor,
    compiled: bool = True,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """(b, s*s) int32 index of the visible surface sample per low-res pixel, -1 where none.

    ``cam_T_obj``: (b, 4, 4) float32 poses in camera ``view``. With ``compiled``, on the CPU
    without back-face culling, by the compiled z-buffer :func:`core.kernels.score.splat_indices`
    (the same pixels up to float32 rounding at pixel borders, tested); otherwise by
    :func:`core.estimator.splat.splat_visible`. ``out``: a contiguous (b, s*s) int32 tensor to write
    (returned).
    """
    if compiled and cam_T_obj.device.type == "cpu" and not maps.cull_backfaces:
        K = maps.K[view].clone()
        K[:2, 2] += 0.5  # floor(u + 0.5) is the pixel
        M = (K @ cam_T_obj[:, :3, :].float()).contiguous()  # (b, 3, 4)
        if out is None:
            out = torch.empty(cam_T_obj.shape[0], maps.s * maps.s, dtype=torch.int32)
        pts = problem.points.float().T.contiguous().numpy()  # (3, N)
        M_np, out_np = M.numpy(), out.numpy()

        def splat(a: int, b: int) -> None:
            splat_indices(pts, M_np[a:b], maps.s, 1e-3, out_np[a:b])

        run_rows(len(M_np), splat, min_rows=8)  # hypotheses on the process's threads
        return out
    rend = splat_visible(
        problem.points,
        problem.normals if maps.cull_backfaces else None,
        cam_T_obj,
        maps.K[view],
        maps.s,
        maps.s,
    )
    index = rend.index.reshape(cam_T_obj.shape[0], -1).to(torch.int32)
    return index if out is None else out.copy_(index)


def corr_log_p(
    problem: Problem, maps: ScoreMaps, view: int, pix: torch.Tensor, c_idx: torch.Tensor
) -> torch.Tensor:
    """``P(u, c) = max over the 3x3 pixels u' around u of log p(c | u')`` (the reference's
    max-pooled correspondence map read at (u, c)), per (pixel, sample) pair.

    :func:`score_poses` uses the per-pixel organisation :func:`corr_scores` (the same sums,
    2.5x faster); this per-pair form is for probes and tests.

    Args:
        pix: (n,) flat low-res pixel indices u; c_idx: (n,) surface-sample indices c.
            ``maps.lse`` must be filled at every neighbour of ``pix`` (see :func:`fill_lse`).

    Returns:
        (n,) float32.
    """
    E = maps.q.shape[-1]
    q_pad = torch.cat([maps.q[view], maps.q.new_zeros(1, E)])  # (s*s + 1, E)
    lse_pad = torch.cat([maps.lse[view], maps.lse[view].new_full((1,), math.inf)])  # off: -inf
    q9 = q_pad[maps.nbr].reshape(-1, 9 * E)  # (s*s, 9 E): each pixel's neighbourhood, one row
    lse9 = lse_pad[maps.nbr]  # (s*s, 9)
    out = torch.empty(len(pix), device=pix.device, dtype=maps.q.dtype)
    for a in range(0, len(pix), 1 << 16):  # blocks of 64 K pixels stay in cache
        p_, c_ = pix[a : a + (1 << 16)], c_idx[a : a + (1 << 16)]
        qn = torch.index_select(q9, 0, p_).reshape(-1, 9, E)  # (b, 9, E)
        k = torch.index_select(problem.keys, 0, c_)  # (b, E)
        lp = torch.bmm(qn, k[:, :, None])[..., 0] - torch.index_select(lse9, 0, p_)  # (b, 9)
        out[a : a + len(p_)] = lp.amax(dim=-1)
    return out


def corr_scores(
    problem: Problem,
    maps: ScoreMaps,
    view: int,
    idx: torch.Tensor,
    pixels: torch.Tensor,
    block_elements: int = 1 << 20,
    compiled: bool = True,
) -> torch.Tensor:
    """Sum over rendered pixels of ``P(u, c_u)`` per hypothesis (the numerator of ``s_C``).

    The same quantity as :func:`corr_log_p` summed per hypothesis, organised per pixel
    instead of per (hypothesis, pixel) pair: for each pixel u of ``pixels`` the matrix of its
    9 neighbours' augmented queries ``[q_u', -lse_u']`` (9, E + 1) is built once and
    multiplied with the augmented keys ``[k_c, 1]`` of the samples that the hypotheses show
    at u (one batched matmul per block of pixels), so no neighbourhood is gathered per pair.
    Off-image neighbours have ``-lse = -inf`` (never the max).

    Args:
        idx: (b, s*s) int32 visible sample per pixel, -1 where none (:func:`render_low`).
        pixels: (P,) int64 flat pixels containing every rendered pixel of ``idx``; ``maps.lse``
            must be filled at all their neighbours.
        block_elements: bounds the (pixels, b, 9) float32 products of one block.
        compiled: on the CPU, the loop :func:`core.kernels.score.corr_sums` over ``idx``'s
            rendered pixels (the same sums to float32 rounding, tested; ~5x faster); False:
            the tensor path above (always on CUDA).

    Returns:
        (b,) float64 sums of ``P(u, c_u)`` (float32 terms) over each hypothesis's rendered
        pixels.
    """
    E, N, b = maps.q.shape[-1], problem.N, idx.shape[0]
    dev = idx.device
    if compiled and dev.type == "cpu":
        q, lse = maps.q[view].contiguous().numpy(), maps.lse[view].contiguous().numpy()
        keys, nbr = problem.keys.contiguous().numpy(), maps.nbr.numpy()
        idx_np, sums = idx.contiguous().numpy(), np.empty(b, dtype=np.float64)

        def corr(a: int, c: int) -> None:
            sums[a:c] = corr_sums(idx_np[a:c], q, lse, keys, nbr)

        run_rows(b, corr, min_rows=8)  # hypotheses on the process's threads
        return torch.from_numpy(sums)
    q_pad = torch.cat([maps.q[view], maps.q.new_zeros(1, E)])  # (s*s + 1, E)
    lse_pad = torch.cat([maps.lse[view], maps.lse[view].new_full((1,), math.inf)])
    qt = torch.cat([q_pad, -lse_pad[:, None]], 1)  # (s*s + 1, E + 1) augmented queries
    # augmented keys, with row N = a dummy for empty pixels (finite products, masked out)
    kt = torch.cat([problem.keys, problem.keys.new_ones(N, 1)], 1)
    kt = torch.cat([kt, kt.new_zeros(1, E + 1)])
    kt[N, E] = 1.0
    total = torch.zeros(b, dtype=torch.float64, device=dev)
    rows = max(1, block_elements // (9 * max(b, 1)))
    for pb in pixels.split(rows):
        q9t = qt[maps.nbr[pb]].transpose(1, 2)  # (p, E + 1, 9)
        c = idx[:, pb].T  # (p, b) samples shown at these pixels by each hypothesis
        shown = c >= 0
        kc = kt[torch.where(shown, c, N).long()]  # (p, b, E + 1)
        lp = torch.bmm(kc, q9t).amax(-1)  # (p, b) = P(u, c_u)
        total += torch.where(shown, lp, 0.0).sum(0, dtype=torch.float64)
    return total


def score_poses(
    problem: Problem, maps: ScoreMaps, world_T_obj: torch.Tensor, chunk: int = 100
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask and correspondence scores (``s_M``, ``s_C`` of the module doc) of hypotheses.

    Args:
        world_T_obj: (H, 4, 4) hypotheses (mm).
        chunk: hypotheses rendered at once (bounds memory; results do not depend on it).

    Returns:
        mask_score (H, V) and corr_score (H, V) in nats per pixel; ``corr_score`` is -inf in
        a view where the hypothesis renders no pixel.
    """
    H, V = world_T_obj.shape[0], problem.V
    dev = problem.device
    mask_score = torch.empty(H, V, device=dev)
    corr_score = torch.empty(H, V, device=dev)
    S = maps.s * maps.s
    for v in range(V):
        cam_T_obj = (problem.cam_T_world[v] @ world_T_obj).float()
        # per chunk of hypotheses, while its rendering is in cache: the mask score, the
        # rendered pixel count and the union of rendered pixels (the same numbers per row as
        # over all hypotheses at once, without (H, s*s) temporaries)
        idx = torch.empty(H, S, dtype=torch.int32, device=dev)
        any_rendered = torch.zeros(S, dtype=torch.bool, device=dev)
        count = torch.empty(H, dtype=torch.int64, device=dev)
        for a in range(0, H, chunk):
            i = render_low(problem, maps, v, cam_T_obj[a : a + chunk], out=idx[a : a + chunk])
            rendered = i >= 0
            any_rendered |= rendered.any(0)
            m = torch.where(rendered, maps.log_m[v], maps.log_not_m[v]).mean(-1)
            mask_score[a : a + chunk, v] = m
            count[a : a + chunk] = rendered.sum(-1)
        need = _dilate3x3(any_rendered, maps.s).nonzero()[:, 0]
        fill_lse(problem, maps, v, need)
        pixels = any_rendered.nonzero()[:, 0]
        total = torch.cat([corr_scores(problem, maps, v, i, pixels) for i in idx.split(chunk)])
        corr_score[:, v] = torch.where(count > 0, total / count.clamp_min(1), -math.inf).float()
    return mask_score, corr_score


def combine_scores(
    problem: Problem, mask_score: torch.Tensor, corr_score: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view totals ``s_M / log 2 + s_C / log N`` (H, V) and their mean over views (H,)."""
    per_view = mask_score / math.log(2) + corr_score / math.log(problem.N)
    return per_view, per_view.mean(dim=-1)
