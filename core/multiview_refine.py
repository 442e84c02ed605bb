"""Multi-view refinement of a given pose (e.g. a single-view estimate) over linked views.

The reference is ``surfemb/scripts/infer_refine_multiview.py`` (EpiSurfEmb, the rows
"+ Multi-view ref." of the paper's Table 1 that start from SurfEmb's single-view estimates):

1. the views are cropped again around the projection of the object's convex hull at the pose
   to refine (the same crop rule as the linked GT crops, :func:`core.crops.crop_box`);
2. the model runs on those crops;
3. the pose is refined with stage 6's objective (:func:`core.refine.refine_pose`) over all
   views **without the mask term** (the script passes no mask logits), BFGS to convergence.
   ``EstimatorConfig.given_refine_mask_term`` adds it (not the reference: with a weak model
   the correspondence term alone can pull the object away from the cameras).

A view where the pose puts the object behind the camera cannot be cropped and is left out.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from core.bop import BopDataset
from core.config import EstimatorConfig
from core.crops import CropSet, crop_box, make_crop_view, outline_points, project_points
from core.models.base import CorrespondenceModel
from core.problem import prepare_problem
from core.refine import refine_pose
from core.surface import KeysCache, sample_surface, surface_keys

__all__ = ["crops_at_pose", "refine_over_views"]


def crops_at_pose(
    dataset: BopDataset,
    crops: CropSet,
    world_T_obj: np.ndarray,
    pad: float = 1.2,
    with_gt: bool = True,
) -> CropSet:
    """The views of ``crops`` cropped again around the object at ``world_T_obj``.

    Args:
        crops: linked crops (their images, cameras and GT index are reused).
        world_T_obj: (4, 4) pose, mm.
        pad: crop side / longer side of the projected hull's bounding box (as the GT crops).
        with_gt: also the GT masks and object coordinates in the new crops (what the oracle
            model reads; a ray cast per view).

    Returns:
        A :class:`CropSet` with the views where the object is in front of the camera,
        ``world_T_obj`` the GT.
    """
    scene = dataset.scene(crops.scene_id)
    mesh = dataset.mesh(crops.obj_id)
    outline = outline_points(mesh)
    views = []
    for v in crops.views:
        uv, depth = project_points(outline, v.cam_T_world @ world_T_obj, v.K)
        if np.any(depth <= 1e-6):
            continue
        box = crop_box(uv, pad)
        views.append(make_crop_view(scene, v.im_id, v.gt_id, res=v.res, box=box, with_gt=with_gt))
    return dataclasses.replace(crops, views=views)


def refine_over_views(
    dataset: BopDataset,
    crops: CropSet,
    model: CorrespondenceModel,
    world_T_obj: np.ndarray,
    config: EstimatorConfig | None = None,
    device: torch.device | str = "cpu",
    keys_cache: KeysCache | None = None,
) -> tuple[np.ndarray, CropSet]:
    """Refine ``world_T_obj`` over the linked views of ``crops`` (see the module doc).

    Args:
        crops: the linked crops of the instance (1 to V views).
        world_T_obj: (4, 4) start pose, mm.
        config: refinement parameters (``refine_*``, ``n_surface``, ``seed``); the mask term
            only with ``given_refine_mask_term`` (the reference leaves it out).
        keys_cache: see :func:`core.surface.surface_keys`.

    Returns:
        The refined ``world_T_obj`` (4, 4) float64 and the crops it was refined on (the start
        pose itself if no view could be cropped).
    """
    cfg = config or EstimatorConfig()
    at_pose = crops_at_pose(dataset, crops, world_T_obj, with_gt=model.reads_gt)
    if not at_pose.views:
        return np.array(world_T_obj, dtype=np.float64), at_pose
    dev = torch.device(device)
    info = dataset.object(crops.obj_id)
    mesh = dataset.mesh(crops.obj_id)
    surface = sample_surface(mesh, cfg.n_surface)
    out = model.infer(at_pose.views, crops.obj_id)
    keys = surface_keys(model, crops.obj_id, surface, dev, keys_cache)
    problem = prepare_problem(
        at_pose,
        out,
        keys,
        surface,
        info.diameter,
        cfg,
        torch.Generator().manual_seed(cfg.seed),
        dev,
        mesh=mesh,
        keys_at=lambda pts: model.keys(crops.obj_id, pts),
        u2_tables=False,  # refinement never reads stage 3's normaliser
    )
    start = torch.as_tensor(np.asarray(world_T_obj), dtype=torch.float64, device=dev)
    traj, _ = refine_pose(
        problem,
        start,
        cfg.refine_max_iter,
        generator=torch.Generator().manual_seed(cfg.seed),
        denominator_keys=cfg.refine_denominator_keys,
        mask_term=cfg.given_refine_mask_term,
        outside_penalty=cfg.refine_outside_penalty,
        float64=cfg.refine_float64,
        max_points=cfg.refine_max_points,
    )
    return np.asarray(traj[-1], dtype=np.float64), at_pose
