"""View model of what every stage shows: the cameras, the meshes and poses, the masks.

Frames and units: world frame of the scene (the sample scenes: table top, z up), mm; crop
pixels in our convention (centre of the top-left pixel at (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.metrics.symmetry import symmetry_transforms
from core.trace import Correspondences, Inputs, Masks, MaskSamples, Result
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.view import style


@dataclass
class CameraView:
    """One view of the crop set.

    Attributes:
        index: view index; ``im_id``: its image id; ``res``: crop size r.
        world_T_cam, cam_T_world: (4, 4) mm; ``K_crop``: (3, 3) crop intrinsics;
        ``K``: (3, 3) full-image intrinsics; ``image_size``: (W, H) of the full image.
        rgb: (r, r, 3) uint8 crop; ``box``: (x0, y0, side) of the crop in the full image, px.
        mask_prob: (r, r) mask probabilities in [0, 1] (None without a mask stage).
        u1_pix: (n, 2) int every drawn u1 of this view (x, y).
        distance: camera centre to the object centre, mm.
        gt_coords: (r, r, 3) float32 GT object coordinates of the first surface hit per
            pixel, mm, valid where ``gt_mask`` (the GT amodal mask, (r, r) bool); both None
            without GT.
    """

    index: int
    im_id: int
    res: int
    world_T_cam: np.ndarray
    cam_T_world: np.ndarray
    K_crop: np.ndarray
    K: np.ndarray
    image_size: tuple[int, int]
    rgb: np.ndarray
    box: tuple[float, float, float]
    mask_prob: np.ndarray | None
    u1_pix: np.ndarray
    distance: float
    gt_coords: np.ndarray | None
    gt_mask: np.ndarray | None


@dataclass
class SceneView:
    """The static part: cameras, object, poses, the correspondence cloud.

    Attributes:
        diameter: object diameter, mm (the error scale's unit, :mod:`.style`).
        cameras: one :class:`CameraView` per view.
        verts, faces, normals: the object mesh, (Nv, 3) float32 mm object frame, (Nf, 3)
            uint32, (Nv, 3) float32.
        surface: (N, 3) float32 surface samples, object frame (p(c|u1) is shown on them).
        symmetries: (S, 4, 4) the object's symmetry transforms, identity first
            (:func:`core.metrics.symmetry.symmetry_transforms`: what every GT distance of a
            surface point is taken over).
        gt_pose, est_pose: (4, 4) world_T_obj (GT None if unknown; the estimate None while
            it runs, a live view); ``ref_pose``: the GT pose if known, else the estimate
            (where p(c|u1) is drawn); ``centre``: (3,) world centre of the mesh at
            ``ref_pose``.
        n_u1: number of drawn u1s (0: single view).
        cloud, cloud_err, cloud_colors: every valid correspondence x (core's
            ``Correspondences.valid``), (M, 3) float32 world mm, (M,) mm or None, (M, 3)
            uint8 error colours.
    """

    diameter: float
    cameras: list[CameraView]
    verts: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    surface: np.ndarray
    symmetries: np.ndarray
    gt_pose: np.ndarray | None
    est_pose: np.ndarray | None
    ref_pose: np.ndarray
    centre: np.ndarray
    n_u1: int
    cloud: np.ndarray
    cloud_err: np.ndarray | None
    cloud_colors: np.ndarray

    def masks_text(self) -> str:
        """The masks stage in one line."""
        if not self.n_u1:
            return "No mask samples in this run (single view)."
        per = ", ".join(f"v{c.index}: {len(c.u1_pix)}" for c in self.cameras)
        return f"Mask probabilities over the crops; {self.n_u1} u1s ({per})."


def estimate_pose_of(sr: SceneRun) -> np.ndarray | None:
    """The run's estimate, world_T_obj (4, 4) float64; None while the estimate runs."""
    res = sr.trace.get(Result) if sr.run is None else sr.run.result
    return None if res is None else np.asarray(res.world_T_obj, dtype=np.float64)


def viewable(sr: SceneRun) -> bool:
    """Whether the scene can be shown yet: it needs a pose to centre on (GT, else the
    estimate, known once the run is done)."""
    return sr.crops.world_T_obj is not None or estimate_pose_of(sr) is not None


def build_scene(sr: SceneRun) -> SceneView:
    """The static view model of a scene run (or of one still running, :func:`viewable`)."""
    tr = sr.trace
    masks: Masks | None = tr.get(Masks)
    samples: MaskSamples | None = tr.get(MaskSamples)
    inputs: Inputs | None = tr.get(Inputs)
    mesh = sr.dataset.mesh(sr.crops.obj_id)
    verts = np.asarray(mesh.vertices, dtype=np.float32)
    gt = sr.crops.world_T_obj
    est = estimate_pose_of(sr)
    if gt is None and est is None:
        raise ValueError("a run without GT is shown once its estimate is done (viewable)")
    ref = np.asarray(gt if gt is not None else est, dtype=np.float64)
    centre = verts.mean(axis=0).astype(np.float64) @ ref[:3, :3].T + ref[:3, 3]
    cams = []
    for i, v in enumerate(sr.crops.views):
        pix = samples.pix[samples.view == i] if samples is not None else np.zeros((0, 2), int)
        cams.append(
            CameraView(
                index=i,
                im_id=int(v.im_id),
                res=int(v.res),
                world_T_cam=np.asarray(v.world_T_cam, dtype=np.float64),
                cam_T_world=np.asarray(v.cam_T_world, dtype=np.float64),
                K_crop=np.asarray(v.K_crop, dtype=np.float64),
                K=np.asarray(v.K, dtype=np.float64),
                image_size=tuple(int(s) for s in v.image_size),
                rgb=v.rgb,
                box=tuple(float(b) for b in v.box),
                mask_prob=None if masks is None else np.asarray(masks.probs[i]),
                u1_pix=np.asarray(pix),
                distance=float(np.linalg.norm(v.world_T_cam[:3, 3] - centre)),
                gt_coords=v.obj_coords,
                gt_mask=v.mask_full,
            )
        )
    corr: Correspondences | None = tr.get(Correspondences)
    diameter = float(sr.diameter)
    if corr is not None:
        ok = corr.valid
        cloud = corr.x[ok].astype(np.float32)
        cloud_err = None if corr.x_err is None else corr.x_err[ok]
    else:
        cloud, cloud_err = np.zeros((0, 3), np.float32), None
    if inputs is not None:
        surface = inputs.surface_points
    elif sr.run is not None:
        surface = sr.run.surface.points
    else:  # a live view before the estimate's first artifact
        surface = np.zeros((0, 3), np.float32)
    return SceneView(
        diameter=diameter,
        cameras=cams,
        verts=verts,
        faces=np.asarray(mesh.faces, dtype=np.uint32),
        normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
        surface=np.asarray(surface, dtype=np.float32),
        symmetries=np.asarray(
            symmetry_transforms(sr.dataset.object(sr.crops.obj_id)), dtype=np.float64
        ),
        gt_pose=None if gt is None else np.asarray(gt, dtype=np.float64),
        est_pose=est,
        ref_pose=ref,
        centre=centre,
        n_u1=0 if samples is None else len(samples.view),
        cloud=cloud,
        cloud_err=cloud_err,
        cloud_colors=style.err_colors(cloud_err, diameter, len(cloud)),
    )
