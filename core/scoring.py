"""Stage 5: SurfEmb's pose score averaged over views, with a point-splat z-buffer.

Per view, at 1/``d`` of the crop resolution (d = 3): queries are average-pooled,
mask log-probabilities max-pooled; each hypothesis is rendered by splatting the
surface samples. With ``M̂`` the rendered mask and ``c_u`` the visible sample at
pixel ``u``:

- mask score ``s_M = mean over all pixels of log p(M̂_u | I)``;
- correspondence score ``s_C = mean over u in M̂ of log p(c_u | u, I)``, the
  image of these log-probabilities max-pooled over 3x3 pixels first;
- view score ``s = s_M / log 2 + s_C / log N``, averaged over views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as Fnn

from core.geometry import scale_intrinsics
from core.problem import Problem, logsumexp_subset
from core.splat import splat_visible


@dataclass
class ScoreMaps:
    """Per-view low-resolution terms of the score.

    Attributes:
        K: (V, 3, 3) float32 intrinsics at low resolution; ``s``: low-res side.
        log_m, log_not_m: (V, s*s) max-pooled log sigmoid(±mask logit).
        q: (V, s*s, E) average-pooled queries; ``lse``: (V, s*s) their log-softmax
            denominators.
    """

    K: torch.Tensor
    s: int
    log_m: torch.Tensor
    log_not_m: torch.Tensor
    q: torch.Tensor
    lse: torch.Tensor


def score_maps(
    problem: Problem, downsample: int, lse_keys: int, mask_floor: float, generator
) -> ScoreMaps:
    """Pool the model outputs to 1/``downsample`` resolution and cache per-pixel terms.

    The softmax denominator is estimated (from ``lse_keys`` keys) where the pooled mask
    probability is at least ``mask_floor``; elsewhere it is ``log N``, a zero query's value.
    """
    V, r, E, d = problem.V, problem.r, problem.E, downsample
    logits = problem.mask_logits[:, None]  # (V, 1, r, r)
    pool = dict(kernel_size=d, stride=d, ceil_mode=True)
    log_m = Fnn.max_pool2d(Fnn.logsigmoid(logits), **pool)[:, 0]
    log_not_m = Fnn.max_pool2d(Fnn.logsigmoid(-logits), **pool)[:, 0]
    s = log_m.shape[-1]
    q = problem.queries.reshape(V, r, r, E).permute(0, 3, 1, 2)
    q_low = Fnn.avg_pool2d(q, **pool).permute(0, 2, 3, 1).reshape(V, s * s, E).contiguous()
    use = log_m.reshape(V, -1) >= math.log(mask_floor)
    lse = torch.full((V, s * s), math.log(problem.N), device=problem.device)
    lse[use] = logsumexp_subset(q_low[use], problem.keys, lse_keys, generator)
    return ScoreMaps(
        K=scale_intrinsics(problem.K, 1.0 / d).float(),
        s=s,
        log_m=log_m.reshape(V, -1),
        log_not_m=log_not_m.reshape(V, -1),
        q=q_low,
        lse=lse,
    )


def max_pool3x3(img: torch.Tensor) -> torch.Tensor:
    """3x3 max filter (stride 1, same size) of images (B, H, W), separable; -inf pads."""
    out = img.clone()
    out[:, :, 1:] = torch.maximum(out[:, :, 1:], img[:, :, :-1])
    out[:, :, :-1] = torch.maximum(out[:, :, :-1], img[:, :, 1:])
    rows = out.clone()
    out[:, 1:] = torch.maximum(out[:, 1:], rows[:, :-1])
    out[:, :-1] = torch.maximum(out[:, :-1], rows[:, 1:])
    return out


def score_poses(
    problem: Problem, maps: ScoreMaps, world_T_obj: torch.Tensor, chunk: int = 100
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask and correspondence scores of pose hypotheses in every view.

    The correspondence log-probability image of a hypothesis (``log p(c_u | u)`` at each
    rendered pixel) is max-pooled over 3x3 pixels before averaging over the rendered mask,
    which makes the score robust to sub-pixel misalignment at 1/3 resolution.

    Args:
        world_T_obj: (H, 4, 4) hypotheses.

    Returns:
        mask_score (H, V) and corr_score (H, V) (``s_M``, ``s_C`` above).
    """
    H, V, s = world_T_obj.shape[0], problem.V, maps.s
    dev = problem.device
    mask_score = torch.empty(H, V, device=dev)
    corr_score = torch.empty(H, V, device=dev)
    floor = -math.log(problem.N)  # a view where nothing renders scores like a uniform guess
    for v in range(V):
        cam_T_obj = (problem.cam_T_world[v] @ world_T_obj).float()
        for start in range(0, H, chunk):
            sl = slice(start, start + chunk)
            rend = splat_visible(problem.points, problem.normals, cam_T_obj[sl], maps.K[v], s, s)
            idx = rend.index.reshape(rend.index.shape[0], -1)  # (b, s*s)
            m = idx >= 0
            mask_score[sl, v] = torch.where(m, maps.log_m[v], maps.log_not_m[v]).mean(-1)
            b_i, p_i = m.nonzero(as_tuple=True)
            k = torch.index_select(problem.keys, 0, idx[b_i, p_i])  # (n, E)
            lp = (k * torch.index_select(maps.q[v], 0, p_i)).sum(-1)
            lp = lp - torch.index_select(maps.lse[v], 0, p_i)
            img = torch.full(m.shape, -math.inf, device=dev)
            img[b_i, p_i] = lp
            img = max_pool3x3(img.reshape(-1, s, s)).reshape(m.shape)
            total = torch.where(m, img, 0.0).sum(-1)
            count = m.sum(-1)
            corr_score[sl, v] = torch.where(count > 0, total / count.clamp_min(1), floor)
    return mask_score, corr_score


def combine_scores(problem: Problem, mask_score: torch.Tensor, corr_score: torch.Tensor):
    """Per-view totals (H, V) and their mean over views (H,)."""
    per_view = mask_score / math.log(2) + corr_score / math.log(problem.N)
    return per_view, per_view.mean(dim=-1)
