"""The EpiSurfEmb estimator: all stages in order, reporting to a trace.

Typical use::

    from core.data.bop import BopDataset
    from core.data.crops import gt_crop_set
    from core.estimator.estimate import estimate_pose
    from core.models.oracle import OracleModel
    from core.trace import MemoryTrace

    ds = BopDataset("sample_scenes")
    crops = gt_crop_set(ds, scene_id=1)
    trace = MemoryTrace()
    run = estimate_pose(crops, OracleModel(ds), ds, trace=trace)
    run.result.world_T_obj, run.result.errors       # (4, 4) mm; errors against GT
    run.draw(view=0, pix=(112, 120))                  # live probe of any pixel (a trace Draw)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from core.config import EstimatorConfig
from core.data.bop import BopDataset
from core.data.crops import CropSet
from core.data.surface import KeysCache, SurfaceSamples, sample_surface, surface_keys
from core.estimator.problem import Normalisers, Problem, prepare_problem
from core.estimator.sampling import DrawBatch, Uniforms, draw_batch, line_segments, sample_u1
from core.estimator.single_view import estimate_single_view
from core.estimator.stages import (
    GroundTruth,
    Progress,
    make_result,
    refine_stage,
    score_stage,
    timed,
    to_np,
)
from core.estimator.triplets import best_triplets
from core.geometry import transform_points
from core.metrics.symmetry import symmetric_point_distance, symmetry_transforms
from core.models.base import CorrespondenceModel
from core.trace import (
    Correspondences,
    Draw,
    EpipolarLine,
    Inputs,
    Masks,
    MaskSamples,
    NullTrace,
    Result,
    Trace,
    Triplets,
)


@dataclass
class Run:
    """The outcome of one estimate: the result, the trace, and what a probe needs."""

    result: Result
    trace: Trace
    problem: Problem
    config: EstimatorConfig
    surface: SurfaceSamples
    gt: GroundTruth | None
    u1_view: torch.Tensor | None = None
    u1_pix: torch.Tensor | None = None
    uniforms: Uniforms | None = None

    def draw(
        self,
        view: int | None = None,
        pix: tuple[int, int] | None = None,
        index: int | None = None,
        seed: int = 0,
    ) -> Draw:
        """Recompute one draw's full distributions on demand (cheap).

        Either ``index`` (a draw of the run: identical to the run's samples) or a pixel
        ``(x, y)`` of ``view`` (a live probe, with uniforms from ``seed``).
        """
        C, K = self.config.n_c_per_u1, self.config.n_u2_per_c
        dev = self.problem.device
        if index is not None:
            if self.u1_view is None:
                raise ValueError("this run has no multi-view draws")
            v = self.u1_view[index : index + 1]
            p = self.u1_pix[index : index + 1]
            u_c, u_u2 = self.uniforms.c[index : index + 1], self.uniforms.u2[index : index + 1]
        else:
            if view is None or pix is None:
                raise ValueError("give a draw index, or a view and a pixel")
            if not (
                0 <= view < self.problem.V
                and 0 <= pix[0] < self.problem.r
                and 0 <= pix[1] < self.problem.r
            ):
                raise ValueError(f"pixel {pix} of view {view} is outside the crops")
            v = torch.tensor([view], device=dev)
            p = torch.tensor([list(pix)], device=dev)
            g = torch.Generator().manual_seed(seed)
            un = Uniforms.draw(1, C, K, g, dev)
            u_c, u_u2 = un.c, un.u2
        batch = draw_batch(self.problem, v, p, u_c, u_u2, keep_full=True)
        return _draw_artifact(self.problem, batch, 0, -1 if index is None else index, self.gt)


def _draw_artifact(
    problem: Problem, b: DrawBatch, i: int, index: int, gt: GroundTruth | None
) -> Draw:
    """A trace Draw for row ``i`` of a batch computed with ``keep_full``."""
    p_c = torch.softmax(b.c_log[i], dim=-1)
    seg = line_segments(problem, b.view[i : i + 1], b.pix[i : i + 1])[0]  # (V, 2, 2)
    lines = []
    for w in range(problem.V):
        if w == int(b.view[i]):
            continue
        ok = b.raster.valid[i, w]
        lines.append(
            EpipolarLine(
                view=w,
                segment=to_np(seg[w]).astype(np.float32),
                pix=to_np(b.raster.uv[i, w][ok]).astype(np.float32),
                log_p_u2=to_np(b.u2_log[i, :, w][:, ok]).astype(np.float32),
            )
        )
    c = problem.points[b.c_idx[i]]
    c_err = x_err = None
    if gt is not None:
        flat = int(b.pix[i, 1]) * problem.r + int(b.pix[i, 0])
        v = int(b.view[i])
        if bool(gt.has[v, flat]):
            true_c = gt.coords[v, flat].to(c)
            c_err = to_np(symmetric_point_distance(c, true_c.expand_as(c), gt.syms))
            true_x = transform_points(gt.world_T_obj, true_c.double()[None])[0]
            x_err = to_np((b.x[i] - true_x).norm(dim=-1))
    return Draw(
        index=index,
        view=int(b.view[i]),
        pix=to_np(b.pix[i]).astype(np.float32),
        p_c=to_np(p_c).astype(np.float32),
        c_idx=to_np(b.c_idx[i]),
        c=to_np(c),
        lines=lines,
        u2_view=to_np(b.view2[i]),
        u2_pix=to_np(b.uv2[i]).astype(np.float32),
        x=to_np(b.x[i]).astype(np.float32),
        ray1_origin=to_np(b.o1[i]),
        ray1_dir=to_np(b.d1[i]),
        ray2_origin=to_np(b.o2[i]),
        ray2_dir=to_np(b.d2[i]),
        c_err=c_err,
        x_err=x_err,
        valid=to_np(b.valid[i]).astype(bool),
    )


def estimate_pose(
    crops: CropSet,
    model: CorrespondenceModel,
    dataset: BopDataset,
    config: EstimatorConfig | None = None,
    trace: Trace | None = None,
    device: torch.device | str = "cpu",
    progress: Progress | None = None,
    keys_cache: KeysCache | None = None,
    normalisers: Normalisers | None = None,
) -> Run:
    """Estimate ``world_T_obj`` of one instance from its linked crops.

    Args:
        crops: linked crops (1 to V views); GT in them is used for diagnostics only.
        model: correspondence model.
        dataset: for the object's mesh and symmetries.
        config: parameters (paper defaults).
        trace: receives artifacts (default: :class:`NullTrace`).
        device: torch device.
        progress: called with the name of each stage as it starts.
        keys_cache: reuse the surface samples' keys across calls with this model (see
            :func:`core.data.surface.surface_keys`).
        normalisers: share the full-key score normalisers with other estimates of the same
            crops (:class:`core.estimator.problem.Normalisers`; eval's multi-view and single-view
            estimates of a set): each pixel's value computed once.
    """
    cfg = config or EstimatorConfig()
    trace = trace or NullTrace()
    dev = torch.device(device)
    say = progress or (lambda _s: None)
    timings: dict[str, float] = {}
    gen = torch.Generator().manual_seed(cfg.seed)
    obj_id = crops.obj_id
    info = dataset.object(obj_id)
    mesh = dataset.mesh(obj_id)
    surface = sample_surface(mesh, cfg.n_surface)

    say("model")
    with timed(timings, "model", dev):
        out = model.infer(crops.views, obj_id)
        keys = surface_keys(model, obj_id, surface, dev, keys_cache)
    with timed(timings, "prepare", dev):
        problem = prepare_problem(
            crops,
            out,
            keys,
            surface,
            info.diameter,
            cfg,
            gen,
            dev,
            mesh=mesh,
            keys_at=lambda pts: model.keys(obj_id, pts),
            normalisers=normalisers,
        )
    syms = symmetry_transforms(info)
    gt = (
        GroundTruth.from_crops(crops, syms, np.asarray(mesh.vertices), dev)
        if trace.active
        else None
    )
    if trace.active:
        trace.emit(
            Inputs(
                obj_id=obj_id,
                n_views=problem.V,
                res=problem.r,
                K_crops=to_np(problem.K),
                cam_T_world=to_np(problem.cam_T_world),
                surface_points=surface.points,
                surface_normals=surface.normals,
                world_T_obj_gt=crops.world_T_obj,
                config=cfg.to_dict(),
            )
        )
        trace.emit(Masks(probs=to_np(torch.sigmoid(problem.mask_logits))))
    if problem.V == 1:
        result = estimate_single_view(
            problem, crops, cfg, trace, gt, timings, gen, say, syms, np.asarray(mesh.vertices)
        )
        return Run(result=result, trace=trace, problem=problem, config=cfg, surface=surface, gt=gt)

    # ---- stage 1: u1 from the masks
    say("sample u1")
    C, Kc = cfg.n_c_per_u1, cfg.n_u2_per_c
    with timed(timings, "sample_u1", dev):
        u1_view, u1_pix = sample_u1(problem, cfg.n_mask_samples, gen)
        uni = Uniforms.draw(cfg.n_mask_samples, C, Kc, gen, dev)
    if trace.active:
        trace.emit(MaskSamples(view=to_np(u1_view), pix=to_np(u1_pix)))

    # ---- stages 2-3: c from p(c|u1), u2 along the epipolar lines, triangulation
    say("sample correspondences")
    xs, cidx, valid, view2, uv2 = [], [], [], [], []
    with timed(timings, "sample_c_u2", dev):
        for s in range(0, cfg.n_mask_samples, cfg.batch_u1):
            sl = slice(s, s + cfg.batch_u1)
            b = draw_batch(problem, u1_view[sl], u1_pix[sl], uni.c[sl], uni.u2[sl])
            xs.append(b.x.reshape(-1, 3))
            cidx.append(b.c_idx[:, :, None].expand(-1, C, Kc).reshape(-1))
            valid.append(b.valid.reshape(-1))
            view2.append(b.view2.reshape(-1))
            uv2.append(b.uv2.reshape(-1, 2))
    x_all, c_idx_all, valid_all = torch.cat(xs), torch.cat(cidx), torch.cat(valid)
    c_all = problem.points[c_idx_all]
    run = Run(
        result=None,
        trace=trace,
        problem=problem,
        config=cfg,
        surface=surface,
        gt=gt,
        u1_view=u1_view,
        u1_pix=u1_pix,
        uniforms=uni,
    )
    if trace.active:
        for i in trace.draws_among(cfg.n_mask_samples):
            trace.emit(run.draw(index=i))
        x_err = None
        if gt is not None:
            x_obj = transform_points(torch.linalg.inv(gt.world_T_obj), x_all)
            x_err = to_np(
                torch.cat(
                    [
                        symmetric_point_distance(a, b.double(), gt.syms)
                        for a, b in zip(x_obj.split(8192), c_all.split(8192), strict=False)
                    ]
                )
            )
        trace.emit(
            Correspondences(
                x=to_np(x_all).astype(np.float32),
                c=to_np(c_all),
                c_idx=to_np(c_idx_all),
                draw=np.repeat(np.arange(cfg.n_mask_samples), C * Kc),
                view2=to_np(torch.cat(view2)),
                u2_pix=to_np(torch.cat(uv2)).astype(np.float32),
                valid=to_np(valid_all),
                x_err=x_err,
            )
        )

    # ---- stage 4: triplets and Kabsch
    say("triplets")
    ok = valid_all.nonzero()[:, 0]
    if len(ok) < 3:
        raise RuntimeError(
            "fewer than 3 valid 3D-3D correspondences: the masks or the "
            "epipolar geometry give nothing to triangulate"
        )
    with timed(timings, "triplets_kabsch", dev):
        tri_idx, snr, poses = best_triplets(
            x_all[ok], c_all[ok], cfg.n_triplets, cfg.n_hypotheses, gen
        )
    pose_err = gt.pose_err(poses) if trace.active and gt is not None else None
    if trace.active:
        trace.emit(
            Triplets(
                idx=to_np(ok[tri_idx]),
                snr=to_np(snr),
                poses=to_np(poses),
                n_drawn=cfg.n_triplets,
                pose_err=pose_err,
            )
        )

    # ---- stages 5 and 6: scoring and refinement (the hypotheses are the triplets' poses)
    poses, total, best, maps = score_stage(
        problem, poses, cfg, trace, gt, timings, gen, say, pose_err=pose_err
    )
    world_T_obj = refine_stage(problem, poses[best], maps, cfg, trace, gt, timings, gen, say)
    run.result = make_result(
        problem,
        crops,
        world_T_obj,
        poses[best],
        float(total[best]),
        timings,
        "multi_view",
        syms,
        np.asarray(mesh.vertices),
    )
    if trace.active:
        trace.emit(run.result)
    return run
