"""Pieces shared by the multi-view estimator and the single-view fallback.

Stage 5 (scoring) and stage 6 (refinement) run the same way in both; the GT
diagnostics and the final errors too. Nothing here knows about viewers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from core.config import EstimatorConfig
from core.data.crops import CropSet
from core.estimator.problem import Problem
from core.estimator.refine import refine_pose
from core.estimator.scoring import ScoreMaps, combine_scores, score_maps, score_poses
from core.metrics.pose_errors import mspd, mssd, rt_errors, symmetric_points
from core.trace import Hypotheses, Refinement, Result, Trace

Progress = Callable[[str], None]


def to_np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


@dataclass
class GroundTruth:
    """GT used for diagnostics only (never by the estimator itself).

    Attributes:
        world_T_obj: (4, 4); ``syms``: (S, 4, 4) symmetry transforms, identity first.
        coords: (V, r*r, 3) GT object coordinates per crop pixel; ``has``: (V, r*r) bool.
        eval_points: (P, 3) model points for pose errors (a subset of the mesh vertices).
    """

    world_T_obj: torch.Tensor
    syms: torch.Tensor
    coords: torch.Tensor
    has: torch.Tensor
    eval_points: torch.Tensor

    @staticmethod
    def from_crops(
        crops: CropSet, syms: np.ndarray, vertices: np.ndarray, device
    ) -> GroundTruth | None:
        v0 = crops.views[0]
        if crops.world_T_obj is None or v0.obj_coords is None:
            return None
        r = crops.res
        coords = np.stack([v.obj_coords.reshape(r * r, 3) for v in crops.views])
        has = np.stack([v.mask_full.reshape(r * r) for v in crops.views])
        step = max(1, len(vertices) // 400)
        return GroundTruth(
            world_T_obj=torch.tensor(crops.world_T_obj, dtype=torch.float64, device=device),
            syms=torch.tensor(syms, dtype=torch.float64, device=device),
            coords=torch.tensor(coords, device=device),
            has=torch.tensor(has, device=device),
            eval_points=torch.tensor(vertices[::step], dtype=torch.float64, device=device),
        )

    @cached_property
    def _gt_points(self) -> torch.Tensor:
        """The GT side of :func:`~core.metrics.pose_errors.mssd`, once
        (:func:`symmetric_points`)."""
        return symmetric_points(self.world_T_obj, self.eval_points, self.syms)

    def pose_err(self, world_T_obj: torch.Tensor, chunk: int = 1000) -> np.ndarray:
        """MSSD (mm) of poses (H, 4, 4) on the subset of model points (``chunk`` poses at a
        time: (chunk, P, 3) float64 points; the errors do not depend on it)."""
        errs = [
            mssd(T, self.world_T_obj, self.eval_points, self.syms, self._gt_points)[0]
            for T in world_T_obj.split(chunk)
        ]
        return to_np(torch.cat(errs)) if errs else np.zeros(0)


@contextmanager
def timed(timings: dict[str, float], name: str, device: torch.device):
    t0 = time.perf_counter()
    yield
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0


def score_stage(
    problem: Problem,
    poses: torch.Tensor,
    cfg: EstimatorConfig,
    trace: Trace,
    gt: GroundTruth | None,
    timings: dict[str, float],
    gen: torch.Generator,
    say: Progress,
    sort: bool = False,
    pose_err: np.ndarray | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int, ScoreMaps]:
    """Stage 5: score hypotheses (H, 4, 4); returns (poses, totals, index of the best, the
    score maps for :func:`refine_stage`).

    With ``sort`` the hypotheses come back in descending score order (best = 0).
    ``pose_err``: (H,) the GT errors of ``poses`` if the caller has them (the trace's
    triplets), else computed for the trace when it has a GT.
    """
    say("score hypotheses")
    with timed(timings, "score", problem.device):
        maps = score_maps(
            problem, cfg.score_downsample, cfg.score_lse_keys, gen, cfg.score_cull_backfaces
        )
        ms, cs = score_poses(problem, maps, poses, cfg.score_chunk)
        per_view, total = combine_scores(problem, ms, cs)
        if sort:
            order = torch.argsort(total, descending=True)
            poses, ms, cs, per_view, total = (t[order] for t in (poses, ms, cs, per_view, total))
            pose_err = None if pose_err is None else pose_err[to_np(order)]
        best = int(total.argmax())
    if trace.active:
        if pose_err is None and gt is not None:
            pose_err = gt.pose_err(poses)
        trace.emit(
            Hypotheses(
                poses=to_np(poses),
                mask_score=to_np(ms.mean(-1)),
                corr_score=to_np(cs.mean(-1)),
                total=to_np(total),
                per_view_total=to_np(per_view),
                best=best,
                pose_err=pose_err,
                per_view_mask=to_np(ms),
                per_view_corr=to_np(cs),
            )
        )
    return poses, total, best, maps


def refine_stage(
    problem: Problem,
    world_T_obj: torch.Tensor,
    maps: ScoreMaps,
    cfg: EstimatorConfig,
    trace: Trace,
    gt: GroundTruth | None,
    timings: dict[str, float],
    gen: torch.Generator,
    say: Progress,
) -> torch.Tensor:
    """Stage 6: refine a pose (4, 4) if the config asks for it; returns the estimate.

    As the reference, the refined pose is the estimate. With ``cfg.refine_keep_if_better``
    (not the reference) it is kept only if its stage-5 score (``maps``, from
    :func:`score_stage`) is not below the start's. The stage-5 scores of the start and the
    end are recorded either way.
    """
    if not cfg.refine:
        return world_T_obj
    say("refine")
    with timed(timings, "refine", problem.device):
        traj, obj = refine_pose(
            problem,
            world_T_obj,
            cfg.refine_max_iter,
            generator=gen,
            denominator_keys=cfg.refine_denominator_keys,
            mask_term=cfg.refine_mask_term,
            outside_penalty=cfg.refine_outside_penalty,
            float64=cfg.refine_float64,
            max_points=cfg.refine_max_points,
        )
        ends = torch.tensor(traj[[0, -1]], dtype=torch.float64, device=problem.device)
        _, (s0, s1) = combine_scores(problem, *score_poses(problem, maps, ends))
        accepted = bool(s1 >= s0) if cfg.refine_keep_if_better else True
    if trace.active:
        err = gt.pose_err(torch.tensor(traj, device=problem.device)) if gt is not None else None
        trace.emit(
            Refinement(
                poses=traj,
                objective=obj,
                pose_err=err,
                score_start=float(s0),
                score_end=float(s1),
                accepted=accepted,
            )
        )
    return ends[1] if accepted else world_T_obj


def make_result(
    problem: Problem,
    crops: CropSet,
    world_T_obj: torch.Tensor,
    unrefined: torch.Tensor,
    score: float,
    timings: dict[str, float],
    method: str,
    syms: np.ndarray,
    vertices: np.ndarray,
) -> Result:
    cam_T_obj = problem.cam_T_world @ world_T_obj
    errors = errors_unrefined = None
    if crops.world_T_obj is not None:
        errors = pose_errors(crops, to_np(world_T_obj), syms, vertices)
        errors_unrefined = pose_errors(crops, to_np(unrefined), syms, vertices)
    return Result(
        world_T_obj=to_np(world_T_obj),
        cam_T_obj=to_np(cam_T_obj),
        score=score,
        timings=dict(timings),
        method=method,
        world_T_obj_unrefined=to_np(unrefined),
        errors=errors,
        errors_unrefined=errors_unrefined,
    )


def pose_errors(
    crops: CropSet, world_T_obj: np.ndarray, syms: np.ndarray, vertices: np.ndarray
) -> dict[str, float]:
    """Errors of a world_T_obj against the crops' GT: MSSD (mm), the worst view's MSPD (px),
    rotation (deg) and translation (mm) against the nearest symmetric GT pose."""
    T = torch.tensor(world_T_obj, dtype=torch.float64)[None]
    G = torch.tensor(crops.world_T_obj, dtype=torch.float64)
    pts = torch.tensor(vertices, dtype=torch.float64)
    syms = torch.tensor(syms, dtype=torch.float64)
    e, arg = mssd(T, G, pts, syms)
    rot, trans = rt_errors(T, G, syms, arg)
    mspds = []
    for v in crops.views:
        cam = torch.tensor(v.cam_T_world, dtype=torch.float64)
        mspds.append(
            float(mspd(cam @ T, cam @ G, torch.tensor(v.K), pts, syms, v.image_size[0])[0])
        )
    return {
        "mssd_mm": float(e[0]),
        "mspd_px": max(mspds),
        "rot_deg": float(rot[0]),
        "trans_mm": float(trans[0]),
    }
