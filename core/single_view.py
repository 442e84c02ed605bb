"""The single-view fallback for one-crop sets (SurfEmb's method).

2D-3D correspondences are drawn from the mask and p(c | u); random triplets of them
give P3P hypotheses (up to 4 each); hypotheses are pruned by how many of a fixed
set of drawn correspondences they reproject within 3 % of the crop; the best
``sv_n_scored`` are scored with SurfEmb's score and the winner is refined.
"""

from __future__ import annotations

import numpy as np
import torch

from core.config import EstimatorConfig
from core.crops import CropSet
from core.geometry import pixel_rays, project, transform_points
from core.p3p import p3p
from core.problem import Problem
from core.sampling import c_logits, sample_inverse_cdf, sample_u1
from core.stages import GroundTruth, Progress, make_result, refine_stage, score_stage, timed, to_np
from core.trace import MaskSamples, Result, Trace


def single_view_hypotheses(
    problem: Problem, n_hyp: int, generator: torch.Generator, inlier_frac: float = 0.03
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """P3P hypotheses ``world_T_obj`` (H, 4, 4) with inlier counts (H,), plus the u and c drawn.

    Returns:
        poses (H, 4, 4), inliers (H,), u1 views (3 n_hyp,), u1 pixels (3 n_hyp, 2).
    """
    view, pix = sample_u1(problem, 3 * n_hyp, generator)
    u = torch.rand(3 * n_hyp, 1, generator=generator, dtype=torch.float64).to(problem.device)
    c_idx = torch.cat(
        [
            sample_inverse_cdf(c_logits(problem, view[s], pix[s]), u[s])[0]
            for s in torch.arange(3 * n_hyp).split(2048)
        ]
    )[:, 0]
    c = problem.points[c_idx].double()
    _, d = pixel_rays(problem.K[0], problem.cam_T_world[0], pix.double())
    d_cam = d @ problem.cam_T_world[0, :3, :3].T  # back to the camera frame
    T_cam, valid = p3p(d_cam.reshape(n_hyp, 3, 3), c.reshape(n_hyp, 3, 3))
    T_cam, valid = T_cam.reshape(-1, 4, 4), valid.reshape(-1)
    T_cam = T_cam[valid]
    in_front = T_cam[:, 2, 3] > 0
    T_cam = T_cam[in_front]
    # inliers among a fixed subset of the drawn correspondences
    m = min(1000, 3 * n_hyp)
    uv_ref, c_ref = pix[:m].double(), c[:m]
    tol = inlier_frac * problem.r
    inl = torch.cat(
        [
            ((project(problem.K[0], transform_points(T, c_ref)) - uv_ref).norm(dim=-1) < tol).sum(
                -1
            )
            for T in T_cam.split(4096)
        ]
    )
    poses = problem.world_T_cam[0] @ T_cam
    return poses, inl, view, pix


def estimate_single_view(
    problem: Problem,
    crops: CropSet,
    cfg: EstimatorConfig,
    trace: Trace,
    gt: GroundTruth | None,
    timings: dict[str, float],
    gen: torch.Generator,
    say: Progress,
    syms: np.ndarray,
    vertices: np.ndarray,
) -> Result:
    """Single-view SurfEmb on a one-crop set (hypotheses, scoring, refinement)."""
    say("single-view hypotheses")
    with timed(timings, "pnp_hypotheses", problem.device):
        poses, inl, view, pix = single_view_hypotheses(problem, cfg.sv_n_hypotheses, gen)
        poses = poses[torch.topk(inl, min(cfg.sv_n_scored, len(inl))).indices]
    if len(poses) == 0:
        raise RuntimeError("single view: no valid P3P hypothesis (check the mask and model)")
    if trace.active:
        trace.emit(MaskSamples(view=to_np(view), pix=to_np(pix)))
    poses, total, best, maps = score_stage(
        problem, poses, cfg, trace, gt, timings, gen, say, sort=True
    )
    world_T_obj = refine_stage(problem, poses[best], maps, cfg, trace, gt, timings, gen, say)
    result = make_result(
        problem,
        crops,
        world_T_obj,
        poses[best],
        float(total[best]),
        timings,
        "single_view",
        syms,
        vertices,
    )
    if trace.active:
        trace.emit(result)
    return result
