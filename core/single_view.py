"""The single-view fallback for one-crop sets (SurfEmb's method).

2D-3D correspondences are drawn from the mask and p(c | u); random triplets of them
give P3P hypotheses (up to 4 each); hypotheses are pruned by how many of a fixed
set of drawn correspondences they reproject within ``inlier_px``; the best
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
from core.refine import refine_pose
from core.sampling import c_logits, sample_inverse_cdf, sample_u1
from core.scoring import combine_scores, score_maps, score_poses
from core.trace import Hypotheses, MaskSamples, Refinement, Trace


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
    gt,
    surface,
    timings: dict,
    gen: torch.Generator,
    say,
    syms: np.ndarray,
    vertices: np.ndarray,
):
    """Single-view SurfEmb on a one-crop set; returns a :class:`core.estimate.Run`."""
    from core.estimate import Run, _np, _result, _timed  # the orchestrator owns these helpers

    dev = problem.device
    say("single-view hypotheses")
    with _timed(timings, "pnp_hypotheses", dev):
        poses, inl, view, pix = single_view_hypotheses(problem, cfg.sv_n_hypotheses, gen)
        keep = torch.topk(inl, min(cfg.sv_n_scored, len(inl))).indices
        poses = poses[keep]
    if len(poses) == 0:
        raise RuntimeError("single view: no valid P3P hypothesis (check the mask and model)")
    if trace.active:
        trace.emit(MaskSamples(view=_np(view), pix=_np(pix)))
    say("score hypotheses")
    with _timed(timings, "score", dev):
        maps = score_maps(problem, cfg.score_downsample, cfg.score_lse_keys, cfg.mask_floor, gen)
        ms, cs = score_poses(problem, maps, poses, cfg.score_chunk)
        per_view, total = combine_scores(problem, ms, cs)
        order = torch.argsort(total, descending=True)
        poses, ms, cs, per_view, total = (t[order] for t in (poses, ms, cs, per_view, total))
    pose_err = gt.pose_err(poses) if gt is not None else None
    if trace.active:
        trace.emit(
            Hypotheses(
                poses=_np(poses),
                mask_score=_np(ms.mean(-1)),
                corr_score=_np(cs.mean(-1)),
                total=_np(total),
                per_view_total=_np(per_view),
                best=0,
                pose_err=pose_err,
            )
        )
    world_T_obj, score = poses[0], float(total[0])
    if cfg.refine:
        say("refine")
        with _timed(timings, "refine", dev):
            traj, obj = refine_pose(
                problem, world_T_obj, cfg.refine_max_iter, cfg.refine_points, generator=gen
            )
        if trace.active:
            err = gt.pose_err(torch.tensor(traj, device=dev)) if gt is not None else None
            trace.emit(Refinement(poses=traj, objective=obj, pose_err=err))
        world_T_obj = torch.tensor(traj[-1], dtype=torch.float64, device=dev)
    result = _result(
        problem, crops, world_T_obj, poses[0], score, timings, "single_view", syms, vertices
    )
    if trace.active:
        trace.emit(result)
    return Run(result=result, trace=trace, problem=problem, config=cfg, surface=surface, gt=gt)
