"""SurfEmb's depth refinement of a single-view estimate (RGB-D), as the reference computes it.

The reference is ``surfemb/scripts/infer_refine_depth.py`` (SurfEmb and EpiSurfEmb). For one
crop and its estimate ``cam_T_obj`` it moves the object along one camera ray by the median
difference between sensor depth and rendered depth over a conservative 2D mask:

1. The sensor depth and its validity (``depth > 0``) are warped into the crop with the crop's
   affine map ``(K_crop K^-1)[:2]`` (bilinear; a crop pixel's depth is valid where the warped
   validity is exactly 1, i.e. every source pixel it mixes is valid).
2. The estimate's depth is rendered in the crop; ``render_mask = depth_render > 0``.
3. Weights ``w_u = |q_u| * sigmoid(mask_logit_u) * render_mask_u * valid_u``, normalised to
   sum 1 (a zero sum fails: the pose is kept). The conservative mask is
   ``w_u > 0.8 max w``.
4. ``delta = median over the mask of (depth_sensor - depth_render)`` (mm).
5. The ray through the weighted centroid ``(sum w_u x_u, sum w_u y_u)`` of the crop,
   ``r = K_crop^-1 (x, y, 1)`` scaled to z = 1, gives ``t' = t + delta r``; the rotation is
   unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DepthRefinement", "depth_refine"]


@dataclass(frozen=True)
class DepthRefinement:
    """Outcome of :func:`depth_refine`.

    Attributes:
        cam_T_obj: (4, 4) refined pose in the crop's camera (mm); the input if it failed.
        ok: False where no pixel had weight (nothing rendered on valid depth).
        delta_mm: the median depth difference applied along the ray (0 if failed).
        n_pixels: pixels of the conservative mask.
    """

    cam_T_obj: np.ndarray
    ok: bool
    delta_mm: float
    n_pixels: int


def depth_refine(
    cam_T_obj: np.ndarray,
    mask_logits: np.ndarray,
    queries: np.ndarray,
    K_crop: np.ndarray,
    K: np.ndarray,
    depth_sensor: np.ndarray,
    depth_render: np.ndarray,
) -> DepthRefinement:
    """Depth-refine one estimate (see the module doc).

    Args:
        cam_T_obj: (4, 4) estimate in the camera of the crop (mm).
        mask_logits: (r, r) the model's mask logits for the crop.
        queries: (r, r, E) the model's query image for the crop.
        K_crop: (3, 3) crop intrinsics; K: (3, 3) full-image intrinsics.
        depth_sensor: (H, W) sensor depth of the full image, mm, 0 where invalid.
        depth_render: (r, r) depth (camera z, mm) of the object rendered at ``cam_T_obj``
            with ``K_crop``, 0 where nothing renders.

    Returns:
        :class:`DepthRefinement`.
    """
    r = mask_logits.shape[-1]
    M = (K_crop @ np.linalg.inv(K))[:2]
    depth = np.asarray(depth_sensor, dtype=np.float32)
    valid = cv2.warpAffine((depth > 0).astype(np.float32), M, (r, r), flags=cv2.INTER_LINEAR)
    valid = valid == 1.0
    depth_crop = cv2.warpAffine(depth, M, (r, r), flags=cv2.INTER_LINEAR)
    w = (
        np.linalg.norm(np.asarray(queries, dtype=np.float64), axis=-1)
        / (1.0 + np.exp(-np.asarray(mask_logits, dtype=np.float64)))
        * (depth_render > 0)
        * valid
    )
    total = w.sum()
    if not total > 0:
        return DepthRefinement(np.array(cam_T_obj, dtype=np.float64), False, 0.0, 0)
    w = w / total
    yy, xx = np.nonzero(w > 0.8 * w.max())
    delta = float(np.median(depth_crop[yy, xx] - depth_render[yy, xx]))
    ys, xs = np.mgrid[0:r, 0:r]
    centre = np.array([(w * xs).sum(), (w * ys).sum(), 1.0])
    ray = np.linalg.solve(K_crop, centre)
    ray = ray / ray[2]
    out = np.array(cam_T_obj, dtype=np.float64)
    out[:3, 3] = out[:3, 3] + ray * delta
    return DepthRefinement(out, True, delta, len(yy))
