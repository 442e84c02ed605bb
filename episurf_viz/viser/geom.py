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

    def plane_corners(self) -> np.ndarray:
        """(4, 3) world corners of the frustum's image (the virtual camera's whole image at
        ``depth``), in order around it."""
        h = self.depth * self.res / (2.0 * self.f)
        corners = np.array(
            [(-h, -h, self.depth), (h, -h, self.depth), (h, h, self.depth), (-h, h, self.depth)]
        )
        return transform(self.world_T_vcam, corners)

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


# --------------------------------------------------------------------------- browser camera


@dataclass(frozen=True)
class BrowserCamera:
    """A pose of the browser's 3D camera: ``position`` and ``look_at`` (3,) world mm,
    ``up`` (3,) the scene's up direction, ``fov``: vertical field of view, radians."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float


#: vertical field of view of the first view (narrower than three.js's 75 deg: less distortion).
FIRST_VIEW_FOV = float(np.radians(50.0))
#: how far from the page centre the framed points may lie, in half page heights: up and down
#: 0.9; left 1.35 and right 0.62 (a 3:2 page is 1.5 half heights wide each side, and the
#: GUI panel covers its right 28 %, from 0.66 half heights right of the centre).
FIT_HEIGHT = 0.9
FIT_LEFT = 1.35
FIT_RIGHT = 0.62


def camera_basis(direction: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(right, up) unit vectors (3,) of a camera that looks along ``-direction``."""
    f = -np.asarray(direction, dtype=np.float64)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    return r, np.cross(r, f)


def fit_distance(
    direction: np.ndarray,
    centre: np.ndarray,
    radius: float,
    points: np.ndarray,
    up: np.ndarray,
    fov: float,
) -> float:
    """Distance from ``centre`` along ``direction`` (unit, (3,)) at which a camera looking at
    ``centre`` sees the sphere (``centre``, ``radius``) and ``points`` (N, 3) within
    :data:`FIT_HEIGHT`, :data:`FIT_LEFT` and :data:`FIT_RIGHT` of the page centre
    (perspective, vertical ``fov``)."""
    r, u = camera_basis(direction, up)
    t = np.tan(fov / 2.0)
    o = np.asarray(points, dtype=np.float64).reshape(-1, 3) - centre
    along, x = o @ direction, o @ r
    side = np.where(x > 0, FIT_RIGHT, FIT_LEFT)
    need = [
        np.max(along + np.abs(x) / (side * t), initial=0.0),
        np.max(along + np.abs(o @ u) / (FIT_HEIGHT * t), initial=0.0),
        radius / np.sin(np.arctan(min(FIT_RIGHT, FIT_HEIGHT) * t)),
    ]
    return float(max(need))


def occluded_share(eye: np.ndarray, targets: np.ndarray, quads: np.ndarray) -> float:
    """Share of the points ``targets`` (N, 3) that some quad hides from ``eye`` (3,).

    ``quads``: (Q, 4, 3) corners in order around each (planar) quad; a point is hidden
    where the segment from ``eye`` to it crosses a quad."""
    hidden = np.zeros(len(targets), bool)
    seg = targets - eye  # (N, 3)
    for q in np.asarray(quads, dtype=np.float64):
        c = q.mean(axis=0)
        e1, e2 = q[1] - q[0], q[3] - q[0]
        n = np.cross(e1, e2)
        den = seg @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((c - eye) @ n) / den
        hit = eye + s[:, None] * seg - c
        a = np.abs(hit @ e1) / (e1 @ e1)
        b = np.abs(hit @ e2) / (e2 @ e2)
        hidden |= (s > 0) & (s < 1) & (a <= 0.5) & (b <= 0.5)
    return float(hidden.mean()) if len(targets) else 0.0


def view_directions(up: np.ndarray, elevations: np.ndarray, step_deg: float = 10.0) -> np.ndarray:
    """(N, 3) unit directions at ``elevations`` (deg above the plane normal to ``up``), every
    ``step_deg`` of azimuth."""
    up = np.asarray(up, dtype=np.float64)
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    el, az = np.meshgrid(np.radians(elevations), np.radians(np.arange(0.0, 360.0, step_deg)))
    el, az = el.reshape(-1, 1), az.reshape(-1, 1)
    return np.cos(el) * (np.cos(az) * a + np.sin(az) * b) + np.sin(el) * up


#: the first view looks from at most this far off the cameras' mean direction, deg.
FIRST_VIEW_CONE = 30.0
#: the part of each image (about its centre, per side) the first view keeps on the page.
FRAMED_IMAGE_PART = 0.5


def first_view(
    centre: np.ndarray,
    radius: float,
    surface: np.ndarray,
    geoms: list[ViewGeom],
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    fov: float = FIRST_VIEW_FOV,
) -> BrowserCamera:
    """The browser camera that frames the object and the cameras' images.

    It looks at ``centre`` (the object's, world mm). Of the directions 20-75 deg above the
    ground and within :data:`FIRST_VIEW_CONE` of the cameras' mean direction, it takes those
    from which no image plane hides any of the object's ``surface`` points (N, 3) world mm
    and every image is seen from its camera's side, and of these the one whose
    :func:`fit_distance` (the object's sphere, ``radius``, and the central
    :data:`FRAMED_IMAGE_PART` of every image on the page) is shortest: the largest object.
    Without such a direction: the least hidden one nearest the mean direction.
    """
    up = np.asarray(up, dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64)
    quads = np.stack([g.plane_corners() for g in geoms])  # (V, 4, 3)
    mid = quads.mean(axis=1, keepdims=True)
    framed = (mid + FRAMED_IMAGE_PART * (quads - mid)).reshape(-1, 3)
    to_cams = np.stack([-g.world_T_vcam[:3, 2] for g in geoms])  # image normals, camera side
    toward = np.mean([g.world_T_cam[:3, 3] - centre for g in geoms], axis=0)
    toward /= max(np.linalg.norm(toward), 1e-9)
    best: tuple[tuple[float, ...], np.ndarray] | None = None
    for d in view_directions(up, np.arange(20.0, 76.0, 5.0)):
        near = float(d @ toward) >= np.cos(np.radians(FIRST_VIEW_CONE))
        dist = fit_distance(d, centre, radius, framed, up, fov)
        eye = centre + d * dist
        front = bool(np.all(np.sum((eye - quads.mean(axis=1)) * to_cams, axis=1) > 0))
        hidden = occluded_share(eye, surface, quads)
        ok = near and front and hidden == 0
        key = (float(ok), -dist if ok else -hidden, float(d @ toward))
        if best is None or key > best[0]:
            best = (key, eye)
    assert best is not None
    return BrowserCamera(best[1], centre.copy(), up, fov)
