"""Linked GT crops: K_crop, GT object coordinates, masks and depth agree."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.data.crops import crop_affine, gt_crop_set, ray_cast_coords
from core.errors import DataError


@pytest.fixture(scope="module")
def crops(sample_dataset):
    return gt_crop_set(sample_dataset, scene_id=1)


def test_crop_set_structure(crops):
    assert 2 <= len(crops) <= 4
    for v in crops.views:
        assert v.rgb.shape == (224, 224, 3)
        assert v.mask_full.shape == (224, 224) and v.obj_coords.shape == (224, 224, 3)
        # every view sees the same world pose
        np.testing.assert_allclose(v.world_T_cam @ v.cam_T_obj, crops.world_T_obj, atol=1e-3)
        # the object fills the crop with the 1.2 margin: its extent spans ~1/1.2 of the side
        ys, xs = np.nonzero(v.mask_full)
        span = max(np.ptp(xs), np.ptp(ys)) + 1
        assert 224 / 1.2 - 4 <= span <= 224 / 1.2 + 2


def test_gt_coordinates_project_to_their_pixels(crops):
    for v in crops.views:
        ys, xs = np.nonzero(v.mask_full)
        pts = v.obj_coords[ys, xs].astype(np.float64)
        rvec, _ = cv2.Rodrigues(v.cam_T_obj[:3, :3])
        uv, _ = cv2.projectPoints(pts, rvec, v.cam_T_obj[:3, 3], v.K_crop, None)
        err = np.linalg.norm(uv[:, 0] - np.stack([xs, ys], 1), axis=1)
        assert err.max() < 0.05
        # and through the full image: K_crop is the crop affine applied to K
        uv_full, _ = cv2.projectPoints(pts, rvec, v.cam_T_obj[:3, 3], v.K, None)
        A = crop_affine(v.box, v.res)
        uv_crop = uv_full[:, 0] @ A[:2, :2].T + A[:2, 2]
        assert np.abs(uv_crop - uv[:, 0]).max() < 1e-6


def test_masks_agree_with_depth(crops):
    for v in crops.views:
        assert v.mask_visib.sum() > 100
        assert not np.any(v.mask_visib & ~v.mask_full)
        z = (v.obj_coords @ v.cam_T_obj[:3, :3].T + v.cam_T_obj[:3, 3])[..., 2]
        # the dataset's depth at visible pixels is the GT surface depth (nearest resampling
        # adds edge pixels, so use the median and a high percentile)
        diff = np.abs(v.depth[v.mask_visib] - z[v.mask_visib])
        assert np.median(diff) < 0.5 and np.percentile(diff, 90) < 5
        # where the object is hidden (away from mask edges, where resampling differs),
        # something in front of it was measured
        kernel = np.ones((5, 5), np.uint8)
        inner = cv2.erode(v.mask_full.astype(np.uint8), kernel) > 0
        far_from_visible = cv2.dilate(v.mask_visib.astype(np.uint8), kernel) == 0
        hidden = inner & far_from_visible & (v.depth > 0)
        if hidden.sum() > 50:
            assert np.median(v.depth[hidden] - z[hidden]) < -1


def test_bad_selection_is_explained(sample_dataset):
    with pytest.raises(DataError, match="no group 99"):
        gt_crop_set(sample_dataset, 1, group=99)
    with pytest.raises(DataError, match="unknown object id 77"):
        gt_crop_set(sample_dataset, 1, obj_id=77)


def test_ray_cast_within_the_hull_box_hits_what_every_pixel_hits(crops, sample_dataset):
    """Rays cast only inside the box of the projected hull find every hit of rays through all
    pixel centres (trimesh directly): crops around the object, a pose half out of the image,
    and one with the object partly behind the camera (then every pixel is cast)."""
    mesh = sample_dataset.mesh(crops.obj_id)
    v = crops.views[0]
    shifted = v.cam_T_obj.copy()
    shifted[0, 3] += 0.6 * shifted[2, 3] * 112 / v.K_crop[0, 0]  # half out of the crop
    behind = v.cam_T_obj.copy()
    behind[2, 3] = 0.0  # the camera centre inside the object's extent
    for cam_T_obj in (v.cam_T_obj, crops.views[-1].cam_T_obj, shifted, behind):
        K = v.K_crop
        mask, coords = ray_cast_coords(mesh, cam_T_obj, K, 224, 200)
        obj_T_cam = np.linalg.inv(cam_T_obj)
        ys, xs = np.mgrid[0:200, 0:224]
        pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1) @ np.linalg.inv(K).T
        dirs = pix @ obj_T_cam[:3, :3].T
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.broadcast_to(obj_T_cam[:3, 3], dirs.shape)
        locs, idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        want = np.zeros(224 * 200, bool)
        want[idx] = True
        assert want.sum() > 500 and np.array_equal(mask.reshape(-1), want)
        np.testing.assert_allclose(coords.reshape(-1, 3)[idx], locs, atol=1e-4)
