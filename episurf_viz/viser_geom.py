"""Geometry and colour helpers of the viser debugger (no viser import; unit-testable).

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

# --------------------------------------------------------------------------- colours


def _lut(anchors: list[tuple[int, int, int]], n: int = 256) -> np.ndarray:
    """(n, 3) uint8 colour table interpolated linearly between anchor colours."""
    a = np.asarray(anchors, dtype=np.float64)
    t = np.linspace(0.0, 1.0, n)
    pos = np.linspace(0.0, 1.0, len(a))
    return np.stack([np.interp(t, pos, a[:, k]) for k in range(3)], axis=1).round().astype(np.uint8)


#: dark blue -> teal -> green -> yellow (perceptually ordered heat map for probabilities).
HEAT_LUT = _lut([(30, 20, 70), (50, 80, 150), (30, 150, 140), (110, 200, 80), (255, 230, 40)])

#: distinct colours, one per drawn object point c (rays, u2s, x's share them).
PALETTE = np.array(
    [
        (230, 25, 75),
        (60, 180, 75),
        (0, 130, 200),
        (245, 130, 48),
        (145, 30, 180),
        (70, 240, 240),
        (240, 50, 230),
        (210, 245, 60),
        (128, 128, 0),
        (0, 128, 128),
    ],
    dtype=np.uint8,
)


def heat_colors(values: np.ndarray, decades: float = 3.0) -> np.ndarray:
    """(N, 3) uint8 heat-map colours of non-negative ``values`` (N,) on a log scale.

    The maximum is the hottest colour and ``decades`` orders of magnitude below it (or
    zero) the coldest, so that a peaked distribution still shows its spread.
    """
    v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0, posinf=0.0)
    v = np.clip(v, 0.0, None)
    top = v.max() if v.size else 0.0
    if top <= 0:
        return np.repeat(HEAT_LUT[:1], len(v), axis=0)
    with np.errstate(divide="ignore"):
        t = 1.0 + np.log10(v / top) / decades
    idx = np.clip((np.nan_to_num(t, neginf=0.0) * 255).astype(np.int64), 0, 255)
    return HEAT_LUT[idx]


def error_colors(err: np.ndarray | None, limit: float, n: int | None = None) -> np.ndarray:
    """(N, 3) uint8: green (0 mm) -> yellow -> red (>= ``limit`` mm); grey-blue where unknown."""
    if err is None:
        return np.tile(np.array([[120, 150, 220]], dtype=np.uint8), (n or 0, 1))
    t = np.clip(np.nan_to_num(np.asarray(err, dtype=np.float64), nan=limit) / limit, 0.0, 1.0)
    green, yellow, red = np.array([0, 200, 60]), np.array([255, 220, 0]), np.array([230, 20, 20])
    lo = t[:, None] < 0.5
    a = np.where(lo, green, yellow)
    b = np.where(lo, yellow, red)
    s = np.where(lo, t[:, None] * 2, t[:, None] * 2 - 1)
    return (a + (b - a) * s).round().astype(np.uint8)


def mask_overlay(rgb: np.ndarray, prob: np.ndarray, alpha: float = 0.65) -> np.ndarray:
    """(r, r, 3) uint8: the crop blended with a heat map of mask probabilities (r, r) in [0, 1]."""
    heat = HEAT_LUT[np.clip((prob * 255).astype(np.int64), 0, 255)].astype(np.float32)
    a = (alpha * np.clip(prob, 0, 1))[..., None] * 0.5 + alpha * 0.5
    out = rgb.astype(np.float32) * (1 - a) + heat * a
    return out.clip(0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- poses


def rot_to_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def wxyz_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_of_handle(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(4, 4) pose from a scene node's ``wxyz`` and ``position``."""
    T = np.eye(4)
    T[:3, :3] = wxyz_to_rot(wxyz)
    T[:3, 3] = position
    return T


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


def ray_segments(origins: np.ndarray, dirs: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Line segments (N, 2, 3) from ``origins`` (N, 3) along unit ``dirs`` for ``lengths`` (N,)."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    return np.stack([o, o + d * np.asarray(lengths).reshape(-1, 1)], axis=1).astype(np.float32)


def triangle_segments(p: np.ndarray) -> np.ndarray:
    """The 3 edges (3, 2, 3) of a triangle with corners ``p`` (3, 3)."""
    return np.stack([p[[0, 1]], p[[1, 2]], p[[2, 0]]]).astype(np.float32)
