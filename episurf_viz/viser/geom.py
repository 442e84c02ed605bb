"""Geometry of the viser debugger's camera views (numpy and OpenCV only; unit-testable).

Each crop is shown as a *virtual* pinhole camera that shares the real camera's
centre, looks through the crop's centre pixel and has its principal point in
the middle of the image, because a viser frustum always has a centred
principal point. The crop image is warped into that virtual camera by the
homography ``H = K_v @ R^T @ K_crop^-1`` (a pure rotation about the camera
centre, so it is exact): every crop pixel then sits on its true 3D ray, and a
marker placed on the frustum's image plane lines up with the picture.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (N, 3) mapped by a pose (4, 4)."""
    return pts @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------- views


@dataclass
class ViewGeom:
    """One crop as a virtual camera with a centred principal point (see the module doc).

    Attributes:
        index: view index; ``res``: crop size r.
        K_crop: (3, 3) crop intrinsics; ``world_T_cam``: (4, 4) real camera pose.
        R: (3, 3) rotation from the virtual camera frame to the real camera frame.
        f: focal length of the virtual camera, px; ``depth``: image-plane depth, mm.
        H: (3, 3) crop pixel -> virtual pixel homography.
    """

    index: int
    res: int
    K_crop: np.ndarray
    world_T_cam: np.ndarray
    R: np.ndarray
    f: float
    depth: float
    H: np.ndarray

    @staticmethod
    def make(index: int, K_crop: np.ndarray, cam_T_world: np.ndarray, res: int, depth: float):
        K_crop = np.asarray(K_crop, dtype=np.float64)
        c = (res - 1) / 2.0
        z = np.linalg.solve(K_crop, np.array([c, c, 1.0]))
        z /= np.linalg.norm(z)
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z], axis=1)  # columns: virtual axes in the camera frame
        f = float(np.sqrt(K_crop[0, 0] * K_crop[1, 1]))
        K_v = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
        H = K_v @ R.T @ np.linalg.inv(K_crop)
        return ViewGeom(
            index, res, K_crop, np.linalg.inv(cam_T_world), R, f, float(depth), H / H[2, 2]
        )

    @property
    def fov(self) -> float:
        """Vertical (= horizontal) field of view of the virtual camera, radians."""
        return float(2 * np.arctan(self.res / 2.0 / self.f))

    @property
    def world_T_vcam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        return self.world_T_cam @ T

    @property
    def frustum_scale(self) -> float:
        """viser ``scale`` that puts the frustum's image plane at ``depth`` (viser's formula)."""
        y = np.tan(self.fov / 2.0)
        return float(self.depth * np.cbrt(y * y / 3.0))

    @property
    def px_size(self) -> float:
        """Size of one pixel on the image plane, mm."""
        return self.depth / self.f

    def warp(self, img: np.ndarray) -> np.ndarray:
        """A crop image (r, r, ...) resampled into the virtual camera."""
        return cv2.warpPerspective(
            img, self.H, (self.res, self.res), flags=cv2.INTER_LINEAR, borderValue=0
        )

    def plane_points(self, pix: np.ndarray, lift: float = 0.995) -> np.ndarray:
        """World points (N, 3) on the image plane (a little in front of it, ``lift``) of crop
        pixels (N, 2) (x, y)."""
        pix = np.asarray(pix, dtype=np.float64).reshape(-1, 2)
        h = np.concatenate([pix, np.ones((len(pix), 1))], axis=1)
        ray_v = np.linalg.solve(self.K_crop, h.T).T @ self.R  # virtual frame, = R^T @ ray
        p_v = ray_v * (self.depth * lift / ray_v[:, 2:3])
        return transform(self.world_T_vcam, p_v)

    def pixel_of_ray(self, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
        """Crop pixel (2,) (x, y) where a world ray meets the image plane (None if it misses)."""
        T = np.linalg.inv(self.world_T_vcam)
        o = T[:3, :3] @ np.asarray(origin, dtype=np.float64) + T[:3, 3]
        d = T[:3, :3] @ np.asarray(direction, dtype=np.float64)
        if abs(d[2]) < 1e-12:
            return None
        t = (self.depth - o[2]) / d[2]
        if t <= 0:
            return None
        p_cam = self.R @ (o + t * d)
        uv = (self.K_crop @ p_cam)[:2] / (self.K_crop @ p_cam)[2]
        return uv
