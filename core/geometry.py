"""Multi-view geometry in torch: poses, projection, epipolar geometry, triangulation, Kabsch.

Conventions (see DEVELOPERS.md): millimetres; 4x4 poses ``a_T_b`` map points of frame ``b``
into frame ``a``; OpenCV camera frame (x right, y down, z forward); the centre of the top-left
pixel is (0, 0), pixel (x, y) is column x, row y. Every function is batched over leading
dimensions (``...``), which broadcast between arguments where that is natural; outputs live on
the inputs' device and in their dtype. Everything works in float32 and float64.

What comes from libraries and what is written here:

- Written by hand, a few lines each, so that the conventions above hold
  exactly (kornia's epipolar and camera helpers use other argument orders, pixel conventions
  and shape rules; its fundamental matrix serves as a test reference):
  Rodrigues' formula (:func:`axis_angle_to_matrix`) with a Taylor branch in theta^2, smooth
  and exactly differentiable at zero; its inverse (:func:`matrix_to_axis_angle`) through
  Markley's quaternion extraction, robust near pi; Shoemake's uniform rotations
  (:func:`random_rotations`), all tested against scipy;
  Kabsch (:func:`kabsch`) with one batched 3x3 SVD in float64 and the determinant fix, finite
  for degenerate inputs (explicit and tested); line clipping / rasterisation and ray
  triangulation, which have no library equivalent with these semantics.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from core.kernels.raster import line_samples

__all__ = [
    "LineRaster",
    "RayTriangulation",
    "axis_angle_to_matrix",
    "axis_angle_to_matrix_jacobian",
    "camera_centre",
    "clip_lines_to_image",
    "epipolar_lines",
    "fundamental_from_cameras",
    "fundamental_from_projections",
    "invert_pose",
    "kabsch",
    "matrix_to_axis_angle",
    "pixel_rays",
    "pose_from_Rt",
    "project",
    "projection_matrix",
    "random_rotations",
    "rasterize_lines",
    "rotation_angle_between",
    "scale_intrinsics",
    "skew",
    "to_homogeneous",
    "transform_points",
    "triangulate_dlt",
    "triangulate_rays",
]


# --------------------------------------------------------------------------------------------
# Basics
# --------------------------------------------------------------------------------------------


def to_homogeneous(x: torch.Tensor) -> torch.Tensor:
    """Append a 1: ``x (..., D) -> (..., D + 1)``."""
    return torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix: ``v (..., 3) -> [v]_x (..., 3, 3)`` with ``[v]_x w = v x w``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).unflatten(-1, (3, 3))


def transform_points(a_T_b: torch.Tensor, pts_b: torch.Tensor) -> torch.Tensor:
    """Map points from frame b to frame a.

    Args:
        a_T_b: (..., 4, 4) rigid (or any affine) pose.
        pts_b: (..., N, 3) points in frame b (mm). Leading dims broadcast with ``a_T_b``'s.

    Returns:
        (..., N, 3) the points in frame a (mm).
    """
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., None, :3, 3]
    return pts_b @ R.transpose(-1, -2) + t


def invert_pose(a_T_b: torch.Tensor) -> torch.Tensor:
    """Rigid inverse: ``a_T_b (..., 4, 4) -> b_T_a (..., 4, 4)`` (R^T, -R^T t; no matrix inv)."""
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(a_T_b)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def broadcast_shapes(*shapes: tuple[int, ...]) -> torch.Size:
    """The broadcast of ``shapes``, as ``torch.broadcast_shapes`` gives it (ValueError if they
    do not broadcast). Computed by numpy: torch's own imports its symbolic-shape machinery
    and sympy (~0.45 s) on its first call."""
    return torch.Size(np.broadcast_shapes(*(tuple(s) for s in shapes)))


def pose_from_Rt(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Assemble a pose: ``R (..., 3, 3)``, ``t (..., 3)`` mm -> ``(..., 4, 4)`` (broadcast)."""
    batch = broadcast_shapes(R.shape[:-2], t.shape[:-1])
    dtype = torch.promote_types(R.dtype, t.dtype)
    out = torch.zeros(*batch, 4, 4, dtype=dtype, device=R.device)
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1
    return out


def camera_centre(cam_T_world: torch.Tensor) -> torch.Tensor:
    """Camera centre in world coordinates: ``cam_T_world (..., 4, 4) -> (..., 3)`` mm (-R^T t)."""
    R = cam_T_world[..., :3, :3]
    t = cam_T_world[..., :3, 3:]
    return (-R.transpose(-1, -2) @ t)[..., 0]


def project(K: torch.Tensor, pts_cam: torch.Tensor) -> torch.Tensor:
    """Pinhole projection of camera-frame points to pixels (no distortion).

    Args:
        K: (..., 3, 3) intrinsics (pixel-centre convention: top-left pixel centre is (0, 0)).
        pts_cam: (..., N, 3) points in the camera frame (mm), leading dims broadcast with K's.

    Returns:
        (..., N, 2) pixel coordinates (x = column, y = row). Points with z <= 0 are projected
        mathematically (division by z, inf at z = 0); callers mask them.
    """
    uvw = pts_cam @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:]


def projection_matrix(K: torch.Tensor, cam_T_world: torch.Tensor) -> torch.Tensor:
    """``P = K [R | t]``: ``K (..., 3, 3)``, ``cam_T_world (..., 4, 4) -> (..., 3, 4)``.

    ``P @ [X_world; 1]`` is proportional to ``[u, v, 1]`` (pixels).
    """
    return K @ cam_T_world[..., :3, :]


def scale_intrinsics(K: torch.Tensor, scale: float) -> torch.Tensor:
    """Intrinsics of the same camera on an image resized by ``scale`` (e.g. 1/3).

    With the pixel-centre convention, a full-resolution pixel coordinate u maps to
    ``(u + 0.5) * scale - 0.5``. ``K (..., 3, 3) -> (..., 3, 3)``.
    """
    S = torch.eye(3, dtype=K.dtype, device=K.device)
    S[0, 0] = S[1, 1] = scale
    S[0, 2] = S[1, 2] = 0.5 * scale - 0.5
    return S @ K


def pixel_rays(
    K: torch.Tensor, cam_T_world: torch.Tensor, uv: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Back-project pixels to world rays.

    Args:
        K: (..., 3, 3) intrinsics.
        cam_T_world: (..., 4, 4) extrinsics.
        uv: (..., N, 2) pixel coordinates (top-left pixel centre at (0, 0)).

    Returns:
        origins (..., N, 3): the camera centre in world coordinates (mm), expanded;
        dirs (..., N, 3): unit ray directions in world coordinates (pointing forward, z_cam > 0).
    """
    Kinv = torch.linalg.inv(K)
    R = cam_T_world[..., :3, :3]
    # world dir = R^T K^-1 [u, v, 1]^T, written as row vectors: uvh @ (R^T K^-1)^T = uvh @ K^-T R
    M = Kinv.transpose(-1, -2) @ R
    d = to_homogeneous(uv) @ M
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    o = camera_centre(cam_T_world)[..., None, :].expand_as(d)
    return o, d


# --------------------------------------------------------------------------------------------
# Epipolar geometry
# --------------------------------------------------------------------------------------------


def fundamental_from_projections(P1: torch.Tensor, P2: torch.Tensor) -> torch.Tensor:
    """Fundamental matrix from two projection matrices.

    Convention: F maps points of view 1 to epipolar lines of view 2, i.e. for every 3D point
    seen at ``u1`` in view 1 and ``u2`` in view 2 (homogeneous pixels) ``u2^T F u1 = 0`` and
    ``F u1`` is the line of view 2 on which ``u2`` lies. (Same convention as
    ``cv2.findFundamentalMat(points1, points2)``.)

    Uses the closed form of Hartley & Zisserman (eq. 17.3): ``F[j, i] = (-1)^(i+j) det[P1
    without row i; P2 without row j]``, valid for any pair of cameras with distinct centres.
    Each P is first scaled to unit Frobenius norm (for float32); the result is scaled to unit
    Frobenius norm (F is only defined up to scale and sign).

    Args:
        P1, P2: (..., 3, 4) projection matrices (pixels from world), broadcast.

    Returns:
        F: (..., 3, 3).
    """
    P1 = P1 / torch.linalg.matrix_norm(P1)[..., None, None]
    P2 = P2 / torch.linalg.matrix_norm(P2)[..., None, None]
    P1, P2 = torch.broadcast_tensors(P1, P2)
    keep = torch.tensor([[1, 2], [0, 2], [0, 1]], device=P1.device)  # rows kept when i removed
    A = P1[..., keep, :]  # (..., 3[i], 2, 4)
    B = P2[..., keep, :]  # (..., 3[j], 2, 4)
    M = torch.cat(
        [
            A[..., None, :, :, :].expand(*A.shape[:-3], 3, 3, 2, 4),  # (..., j, i, 2, 4)
            B[..., :, None, :, :].expand(*B.shape[:-3], 3, 3, 2, 4),
        ],
        dim=-2,
    )  # (..., j, i, 4, 4)
    ij = torch.arange(3, device=P1.device)
    sign = 1.0 - 2.0 * ((ij[:, None] + ij[None, :]) % 2).to(P1.dtype)
    F = torch.linalg.det(M) * sign
    return F / torch.linalg.matrix_norm(F)[..., None, None]


def fundamental_from_cameras(
    K1: torch.Tensor, cam1_T_world: torch.Tensor, K2: torch.Tensor, cam2_T_world: torch.Tensor
) -> torch.Tensor:
    """Fundamental matrix of two calibrated cameras (convention of
    :func:`fundamental_from_projections`: ``u2^T F u1 = 0``, F maps view-1 points to view-2
    lines).

    ``F = K2^-T [t]_x R K1^-1`` with ``[R | t] = cam2_T_cam1``; scaled to unit Frobenius norm.

    Args:
        K1, K2: (..., 3, 3) intrinsics; cam1_T_world, cam2_T_world: (..., 4, 4). Broadcast.

    Returns:
        F: (..., 3, 3).
    """
    c2_T_c1 = cam2_T_world @ invert_pose(cam1_T_world)
    R = c2_T_c1[..., :3, :3]
    t = c2_T_c1[..., :3, 3]
    t = t / torch.linalg.vector_norm(t, dim=-1, keepdim=True).clamp_min(torch.finfo(t.dtype).tiny)
    E = skew(t) @ R
    F = torch.linalg.inv(K2).transpose(-1, -2) @ E @ torch.linalg.inv(K1)
    return F / torch.linalg.matrix_norm(F)[..., None, None]


def _normalise_lines(lines: torch.Tensor) -> torch.Tensor:
    """Scale lines to a^2 + b^2 = 1; degenerate lines (a = b = 0) are left as they are."""
    n = torch.linalg.vector_norm(lines[..., :2], dim=-1, keepdim=True)
    return lines / torch.where(n > 0, n, torch.ones_like(n))


def epipolar_lines(F: torch.Tensor, uv1: torch.Tensor) -> torch.Tensor:
    """Epipolar lines in view 2 of pixels of view 1.

    Args:
        F: (..., 3, 3) with ``u2^T F u1 = 0`` (see :func:`fundamental_from_projections`).
        uv1: (..., N, 2) pixels of view 1.

    Returns:
        lines (..., N, 3) = (a, b, c) in view 2, scaled so that a^2 + b^2 = 1: then
        ``a x + b y + c`` is the signed distance (pixels) of pixel (x, y) to the line.
        (A pixel exactly at view 1's epipole has no line: it comes out as (0, 0, c), which
        :func:`clip_lines_to_image` flags invalid.)
    """
    return _normalise_lines(to_homogeneous(uv1) @ F.transpose(-1, -2))


def clip_lines_to_image(
    lines: torch.Tensor, width: int, height: int, margin: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Segment of each line inside the pixel-centre box ``[0, W-1] x [0, H-1]`` (grown by
    ``margin`` px on every side: 0.5 gives the pixels' edges' box).

    Args:
        lines: (..., N, 3) lines ``a x + b y + c = 0`` (pixels; any scale, normalised here).
        width, height: image size W, H in pixels.
        margin: how far the box reaches beyond the outer pixel centres, px.

    Returns:
        p0, p1: (..., N, 2) segment end points (x, y), ordered along the direction (-b, a);
            for invalid lines both are the box centre (finite, meaningless).
        valid: (..., N) bool, False where the line misses the box (or is degenerate, a = b = 0).
    """
    n = torch.linalg.vector_norm(lines[..., :2], dim=-1)
    tiny = torch.finfo(lines.dtype).tiny
    a, b, c = _normalise_lines(lines).unbind(-1)
    cx, cy = 0.5 * (width - 1), 0.5 * (height - 1)
    s = a * cx + b * cy + c  # signed distance of the box centre to the line
    foot = torch.stack([cx - s * a, cy - s * b], dim=-1)
    d = torch.stack([-b, a], dim=-1)  # unit direction
    lo = torch.full((2,), -margin if margin else 0.0, dtype=lines.dtype, device=lines.device)
    hi = torch.tensor(
        [width - 1 + margin, height - 1 + margin], dtype=lines.dtype, device=lines.device
    )
    # Slab intersection (Liang-Barsky) in the parameter t of foot + t d.
    eps = 1e-12
    par = d.abs() <= eps
    dsafe = torch.where(par, torch.ones_like(d), d)
    ta = (lo - foot) / dsafe
    tb = (hi - foot) / dsafe
    inf = torch.full_like(ta, math.inf)
    inside_slab = (foot >= lo) & (foot <= hi)
    tmin_ax = torch.where(par, torch.where(inside_slab, -inf, inf), torch.minimum(ta, tb))
    tmax_ax = torch.where(par, torch.where(inside_slab, inf, -inf), torch.maximum(ta, tb))
    t0 = tmin_ax.amax(dim=-1)
    t1 = tmax_ax.amin(dim=-1)
    valid = (t0 <= t1) & (n > tiny) & torch.isfinite(t0) & torch.isfinite(t1)
    t0 = torch.where(valid, t0, torch.zeros_like(t0))
    t1 = torch.where(valid, t1, torch.zeros_like(t1))
    p0 = (foot + t0[..., None] * d).clamp(lo, hi)
    p1 = (foot + t1[..., None] * d).clamp(lo, hi)
    centre = torch.tensor([cx, cy], dtype=lines.dtype, device=lines.device)
    p0 = torch.where(valid[..., None], p0, centre)
    p1 = torch.where(valid[..., None], p1, centre)
    return p0, p1, valid


class LineRaster(NamedTuple):
    """Pixels along lines, padded to a fixed length L (see :func:`rasterize_lines`).

    uv: (..., N, L, 2) float positions (x, y) exactly on the line (pixels).
    pix: (..., N, L, 2) int64 pixel (x, y) = uv rounded; inside the image wherever valid,
        (0, 0) where invalid (safe to gather, but must be masked).
    flat: (..., N, L) int64 flat pixel index ``y * W + x`` (0 where invalid).
    valid: (..., N, L) bool: the sample is a real raster pixel inside the image.
    """

    uv: torch.Tensor
    pix: torch.Tensor
    flat: torch.Tensor
    valid: torch.Tensor


RASTER_EXTENTS = ("rounded", "centres")


def rasterize_lines(
    lines: torch.Tensor,
    width: int,
    height: int,
    num_samples: int | None = None,
    compiled: bool | None = None,
    extent: str = "rounded",
) -> LineRaster:
    """Rasterise lines into the pixels of a W x H image (digital differential analyser).

    Each line is sampled at every integer coordinate of its major axis (x for |slope| <= 1,
    else y) inside the image; the minor coordinate is the exact line value, rounded for
    ``pix``. So each line gives an 8-connected chain of distinct pixels, one per column (or
    row), spaced 1 px along the major axis (1 to sqrt(2) px along the line), every rounded
    pixel within 0.5 px of the line. Which samples count (``extent``):

    - ``rounded`` (the reference's ``epipolar.lines_raster``): every sample whose *rounded*
      minor coordinate is a pixel of the image, i.e. exact minor values in [-0.5, size - 0.5)
      (round half to even, as torch and numpy round); ``uv`` stays on the line, up to 0.5 px
      outside the pixel-centre box;
    - ``centres``: only samples inside the pixel-centre box [0, W - 1] x [0, H - 1]
      (:func:`clip_lines_to_image`; a line grazing the image's edge loses its half-pixel
      strip), the minor coordinate clamped into it against rounding.

    Samples past the segment, and every sample of a line that misses the image, are padding
    flagged ``valid = False`` (out-of-image raster points never count as valid).

    Args:
        lines: (..., N, 3) lines ``a x + b y + c = 0`` in pixels (any scale).
        width, height: image size W, H.
        num_samples: padded length L; default ``max(W, H)``, the most any line can need
            (with a smaller L, the pixels past the first L of a line are dropped).
        compiled: the per-sample pass in one compiled loop
            (:func:`core.kernels.raster.line_samples`, the same numbers); None: on the CPU.
        extent: ``rounded`` or ``centres`` (above).

    Returns:
        :class:`LineRaster` with shapes (..., N, L, 2) / (..., N, L).
    """
    if extent not in RASTER_EXTENTS:
        raise ValueError(f"extent must be one of {', '.join(RASTER_EXTENTS)}, got {extent!r}")
    L = max(width, height) if num_samples is None else num_samples
    rounded = extent == "rounded"
    walk = _LineWalk.of(lines, width, height, rounded)
    margin = math.inf if rounded else 0.0  # the minor coordinate's clamp beyond the centres
    if compiled is None:
        compiled = lines.device.type == "cpu" and lines.dtype == torch.float64
    if compiled:
        shape = walk.x_major.shape
        uv = torch.empty(*shape, L, 2, dtype=torch.float64)
        pix = torch.empty(*shape, L, 2, dtype=torch.int64)
        flat = torch.empty(*shape, L, dtype=torch.int64)
        valid = torch.empty(*shape, L, dtype=torch.bool)
        out = (t.view(-1, *t.shape[len(shape) :]).numpy() for t in (uv, pix, flat, valid))
        line_samples(*(t.reshape(-1).contiguous().numpy() for t in walk), width, margin, *out)
        return LineRaster(uv=uv, pix=pix, flat=flat, valid=valid)
    return walk.samples(L, width, margin, rounded)


class _LineWalk(NamedTuple):
    """Per line (shape (..., N)) what :func:`rasterize_lines` walks along: the major axis
    (``x_major``: x, else y), its first and last integer coordinate ``start``, ``stop`` in
    the image, ``ok`` (the line meets the image), the line's minor coordinate as
    ``-(num_coef * major + c) / den`` and the last minor pixel ``size_minor``. The fields'
    order is the argument order of :func:`core.kernels.raster.line_samples`."""

    x_major: torch.Tensor
    start: torch.Tensor
    stop: torch.Tensor
    ok: torch.Tensor
    num_coef: torch.Tensor
    c: torch.Tensor
    den: torch.Tensor
    size_minor: torch.Tensor

    @staticmethod
    def of(lines: torch.Tensor, width: int, height: int, rounded: bool) -> _LineWalk:
        """The walks of lines (..., N, 3) in a W x H image, clipped to the pixel-centre box
        (widened by half a pixel when ``rounded``)."""
        p0, p1, ok = clip_lines_to_image(lines, width, height, margin=0.5 if rounded else 0.0)
        a, b, c = _normalise_lines(lines).unbind(-1)
        x_major = b.abs() >= a.abs()  # direction (-b, a) mostly along x
        m0 = torch.where(x_major, p0[..., 0], p0[..., 1])
        m1 = torch.where(x_major, p1[..., 0], p1[..., 1])
        tol = 1e-6 if lines.dtype == torch.float64 else 1e-3
        start = torch.ceil(torch.minimum(m0, m1) - tol)
        stop = torch.floor(torch.maximum(m0, m1) + tol)
        size_major = torch.where(
            x_major, torch.full_like(m0, width - 1), torch.full_like(m0, height - 1)
        )
        size_minor = torch.where(
            x_major, torch.full_like(m0, height - 1), torch.full_like(m0, width - 1)
        )
        den = torch.where(x_major, b, a)
        return _LineWalk(
            x_major=x_major,
            start=start.clamp_min(0),
            stop=torch.minimum(stop, size_major),
            ok=ok,
            num_coef=torch.where(x_major, a, b),
            c=c,
            den=torch.where(den.abs() > 0, den, torch.ones_like(den)),
            size_minor=size_minor,
        )

    def samples(self, L: int, width: int, margin: float, rounded: bool) -> LineRaster:
        """The walks' first L samples in torch passes (what ``line_samples`` computes)."""
        k = torch.arange(L, dtype=self.start.dtype, device=self.start.device)
        major = self.start[..., None] + k  # (..., N, L)
        valid = self.ok[..., None] & (major <= self.stop[..., None])
        # minor coordinate on the line: x-major: y = -(a x + c) / b ; y-major: x = -(b y + c) / a
        minor = -(self.num_coef[..., None] * major + self.c[..., None]) / self.den[..., None]
        size_minor = self.size_minor[..., None]
        minor = torch.minimum(minor.clamp_min(-margin if rounded else 0.0), size_minor + margin)
        rmin = torch.round(minor)  # what the reference keeps: the rounded pixel inside
        valid = valid & (rmin >= 0) & (rmin <= size_minor)
        major = torch.where(valid, major, torch.zeros_like(major))
        minor = torch.where(valid, minor, torch.zeros_like(minor))
        xm = self.x_major[..., None]
        x = torch.where(xm, major, minor)
        y = torch.where(xm, minor, major)
        uv = torch.stack([x, y], dim=-1)
        pix = torch.round(uv).to(torch.int64)
        flat = pix[..., 1] * width + pix[..., 0]
        return LineRaster(uv=uv, pix=pix, flat=flat, valid=valid)


# --------------------------------------------------------------------------------------------
# Triangulation
# --------------------------------------------------------------------------------------------


class RayTriangulation(NamedTuple):
    """Result of :func:`triangulate_rays`.

    x: (..., 3) midpoint of the closest approach (mm).
    t1, t2: (...,) ray parameters of the two closest points (``o + t d``; with unit dirs, the
        distance along each ray; negative = behind that ray's origin).
    gap: (...,) distance between the two closest points (mm).
    valid: (...,) bool, False for (near-)parallel rays (then ``t1 = 0``, x is the midpoint
        between o1 and its foot on ray 2, finite).
    """

    x: torch.Tensor
    t1: torch.Tensor
    t2: torch.Tensor
    gap: torch.Tensor
    valid: torch.Tensor


def triangulate_rays(
    o1: torch.Tensor,
    d1: torch.Tensor,
    o2: torch.Tensor,
    d2: torch.Tensor,
    min_sin_angle: float = 1e-6,
) -> RayTriangulation:
    """Midpoint triangulation of two rays ``o + t d``.

    Uses the cross product ``n = d1 x d2`` (no cancellation in ``|n|^2``):
    ``t1 = ((o2 - o1) x d2) . n / |n|^2``, ``t2 = ((o2 - o1) x d1) . n / |n|^2``.

    Args:
        o1, d1, o2, d2: (..., 3) origins (mm) and directions (any length, broadcast).
        min_sin_angle: rays whose angle has a sine below this are flagged parallel.

    Returns:
        :class:`RayTriangulation`.
    """
    o1, d1, o2, d2 = torch.broadcast_tensors(o1, d1, o2, d2)
    n = torch.linalg.cross(d1, d2)
    nn = (n * n).sum(-1)
    l1 = (d1 * d1).sum(-1)
    l2 = (d2 * d2).sum(-1)
    valid = nn > (min_sin_angle**2) * l1 * l2
    nn_safe = torch.where(valid, nn, torch.ones_like(nn))
    w = o2 - o1
    t1 = (torch.linalg.cross(w, d2) * n).sum(-1) / nn_safe
    t2 = (torch.linalg.cross(w, d1) * n).sum(-1) / nn_safe
    t2_par = (w * d2).sum(-1).neg() / l2.clamp_min(torch.finfo(l2.dtype).tiny)
    t1 = torch.where(valid, t1, torch.zeros_like(t1))
    t2 = torch.where(valid, t2, t2_par)
    q1 = o1 + t1[..., None] * d1
    q2 = o2 + t2[..., None] * d2
    x = 0.5 * (q1 + q2)
    gap = torch.linalg.vector_norm(q1 - q2, dim=-1)
    return RayTriangulation(x=x, t1=t1, t2=t2, gap=gap, valid=valid)


def triangulate_dlt(
    P1: torch.Tensor, P2: torch.Tensor, uv1: torch.Tensor, uv2: torch.Tensor
) -> torch.Tensor:
    """Linear (DLT) two-view triangulation, the same algebraic system as
    ``cv2.triangulatePoints``: the rows ``u P[2] - P[0]``, ``v P[2] - P[1]`` of both views,
    solved for the right singular vector of the smallest singular value (batched SVD).

    Args:
        P1, P2: (..., 3, 4) projection matrices (pixels from world).
        uv1, uv2: (..., N, 2) pixels in view 1 / 2 (leading dims broadcast with the P's).

    Returns:
        (..., N, 3) world points (mm). A solution at infinity (w = 0) gives inf / nan.

    A batched 4x4 SVD per point is slow-ish on a CPU (about 1 s per 100k points on 2 cores);
    :func:`triangulate_rays` is the fast closed form (about 20x faster).
    """
    P1 = P1[..., None, :, :]
    P2 = P2[..., None, :, :]
    rows = [
        uv1[..., 0:1] * P1[..., 2, :] - P1[..., 0, :],
        uv1[..., 1:2] * P1[..., 2, :] - P1[..., 1, :],
        uv2[..., 0:1] * P2[..., 2, :] - P2[..., 0, :],
        uv2[..., 1:2] * P2[..., 2, :] - P2[..., 1, :],
    ]
    A = torch.stack(torch.broadcast_tensors(*rows), dim=-2)  # (..., N, 4, 4)
    Vh = torch.linalg.svd(A)[2]
    X = Vh[..., -1, :]
    return X[..., :3] / X[..., 3:]


# --------------------------------------------------------------------------------------------
# Rigid alignment
# --------------------------------------------------------------------------------------------


def kabsch(
    src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Least-squares rigid transform (Kabsch / Umeyama without scale), batched.

    Minimises ``sum_i w_i |dst_i - (R src_i + t)|^2`` over proper rotations (det R = +1, the
    determinant sign fix) and translations.

    Degenerate inputs (collinear, coincident or all-zero-weight points) give a finite proper
    rotation (one of the minimisers; for collinear points it maps the line onto the line).
    The 3x3 SVD runs in float64 whatever the input dtype (negligible cost; 1,000 triplets take
    a few ms on a CPU); the result has the inputs' dtype. Not meant for autograd.

    Args:
        src, dst: (..., N, 3) corresponding points (mm), e.g. object and world points.
        weights: optional (..., N) non-negative weights (broadcast); default uniform.

    Returns:
        dst_T_src: (..., 4, 4).
    """
    if weights is None:
        w = torch.ones_like(src[..., 0])
    else:
        w = weights.to(src.dtype)
    w = torch.broadcast_to(w, broadcast_shapes(w.shape, src.shape[:-1], dst.shape[:-1]))
    wsum = w.sum(-1, keepdim=True)
    tiny = torch.finfo(src.dtype).tiny
    # all-zero weights: fall back to uniform weights
    w = torch.where(wsum > tiny, w, torch.ones_like(w))
    wn = (w / w.sum(-1, keepdim=True))[..., None]  # (..., N, 1)
    cs = (wn * src).sum(-2)
    cd = (wn * dst).sum(-2)
    H = (src - cs[..., None, :]).transpose(-1, -2) @ (wn * (dst - cd[..., None, :]))  # (..., 3, 3)
    # The 3x3 SVD is cheap: run it in float64 (except on MPS, which lacks it), scale-normalised
    # (an all-zero H stays 0 and gives the identity).
    work = H.dtype if H.device.type == "mps" else torch.float64
    Hw = H.to(work)
    Hw = Hw / torch.linalg.matrix_norm(Hw).clamp_min(torch.finfo(work).tiny)[..., None, None]
    U, _, Vh = torch.linalg.svd(Hw)
    # R = V diag(1, 1, det(V U^T)) U^T = v1 u1^T + v2 u2^T + (v1 x v2)(u1 x u2)^T: the third
    # term is the determinant sign fix, and it only uses the two dominant singular pairs (the
    # third one is arbitrary for coplanar points, e.g. triplets).
    u1, u2 = U[..., :, 0], U[..., :, 1]
    v1, v2 = Vh[..., 0, :], Vh[..., 1, :]
    u3 = torch.linalg.cross(u1, u2)
    v3 = torch.linalg.cross(v1, v2)
    R = (
        v1[..., :, None] * u1[..., None, :]
        + v2[..., :, None] * u2[..., None, :]
        + v3[..., :, None] * u3[..., None, :]
    ).to(src.dtype)
    t = cd - (R @ cs[..., None])[..., 0]
    return pose_from_Rt(R, t)


# --------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vector (axis * angle, radians) ``(..., 3) -> (..., 3, 3)``.

    ``R = I + A [w]_x + B [w]_x^2`` with ``A = sin(t)/t`` and ``B = (1 - cos t)/t^2`` evaluated
    from ``t^2`` (smooth everywhere) with a Taylor branch for small angles, so the function and
    its autograd gradient are exact and finite at 0 (``dR/dw_k = [e_k]_x`` there).
    """
    w = rotvec
    t2 = (w * w).sum(-1)
    small = t2 < 1e-4  # t < 1e-2
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    A_big = torch.sin(t) / t
    h = 0.5 * t
    B_big = 0.5 * (torch.sin(h) / h) ** 2  # = (1 - cos t) / t^2 without cancellation
    # Taylor series to t^6 (truncation error < 1e-20 on the branch range).
    A_small = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42))
    B_small = 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56)))
    A = torch.where(small, A_small, A_big)[..., None, None]
    B = torch.where(small, B_small, B_big)[..., None, None]
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + A * W + B * (W @ W)


_SKEW_BASIS = np.array(
    [
        [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
        [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
        [[0, -1, 0], [1, 0, 0], [0, 0, 0]],
    ],
    dtype=np.float64,
)  # [e_k]_x, k = 0, 1, 2


def axis_angle_to_matrix_jacobian(rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`axis_angle_to_matrix` of one rotation vector and its derivative, in numpy.

    The same formula and branches (``A(t^2)``, ``B(t^2)``, Taylor below t = 1e-2); the
    derivative in closed form, ``dR/dw_k = 2 w_k (A' W + B' W^2) + A E_k + B (E_k W + W E_k)``
    with ``W = [w]_x``, ``E_k = [e_k]_x`` and ``'`` the derivative in ``t^2``: what autograd
    computes through the torch function, to float64 rounding, without its per-call cost
    (stage 6 calls it once per objective evaluation).

    Args:
        rotvec: (3,) float64, axis * angle (radians).

    Returns:
        R (3, 3) and dR (3, 3, 3) float64, ``dR[k] = dR / d rotvec[k]``.
    """
    w = np.asarray(rotvec, dtype=np.float64)
    t2 = float(w @ w)
    if t2 < 1e-4:
        A = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42))
        B = 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56)))
        dA = -1 / 6 + t2 / 60 - t2 * t2 / 1680
        dB = 0.5 * (-1 / 12 + t2 / 180 - t2 * t2 / 6720)
    else:
        t = math.sqrt(t2)
        s, c = math.sin(t), math.cos(t)
        A = s / t
        h = 0.5 * t
        sh = math.sin(h) / h
        B = 0.5 * sh * sh
        dA = (t * c - s) / (2 * t2 * t)  # dA/dt / (2 t)
        dsh = (h * math.cos(h) - math.sin(h)) / (h * h)  # d(sin h / h)/dh
        dB = sh * dsh / (4 * t)  # (0.5 * 2 sh * dsh * 1/2) / (2 t)
    W = np.tensordot(w, _SKEW_BASIS, 1)
    W2 = W @ W
    R = np.eye(3) + A * W + B * W2
    EW = _SKEW_BASIS @ W  # (3, 3, 3): E_k W
    dR = 2 * w[:, None, None] * (dA * W + dB * W2) + A * _SKEW_BASIS + B * (EW + W @ _SKEW_BASIS)
    return R, dR


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``(..., 3, 3) -> `` rotation vector ``(..., 3)`` with angle in [0, pi].

    Markley's quaternion extraction: of the four ways to read a unit quaternion off ``R``, the
    one whose divisor (``1 + tr R``, or ``1 + 2 R_ii - tr R``) is largest, so no division by
    a small number anywhere (accurate near 0 and pi); then ``angle = 2 atan2(|v|, w)`` with
    ``w >= 0`` and ``rotvec = v * angle / |v|`` (``2 v / w`` to first order at ``|v| = 0``).
    At exactly pi the sign of the axis is arbitrary.
    """
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    diag = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], tr], -1)  # (..., 4)
    pick = diag.argmax(-1)  # 0-2: a diagonal entry largest, 3: the trace
    d01, d02, d12 = (
        m[..., 0, 1] + m[..., 1, 0],
        m[..., 0, 2] + m[..., 2, 0],
        m[..., 1, 2] + m[..., 2, 1],
    )
    s21, s02, s10 = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )
    one = torch.ones_like(tr)
    # candidate quaternions (x, y, z, w), each 4 |q_k|^2 times its own largest component
    cands = torch.stack(
        [
            torch.stack([1 + 2 * m[..., 0, 0] - tr, d01, d02, s21], -1),
            torch.stack([d01, 1 + 2 * m[..., 1, 1] - tr, d12, s02], -1),
            torch.stack([d02, d12, 1 + 2 * m[..., 2, 2] - tr, s10], -1),
            torch.stack([s21, s02, s10, one + tr], -1),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    q = torch.take_along_dim(cands, pick[..., None, None].expand(*pick.shape, 1, 4), -2)[..., 0, :]
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., 3:] < 0, -q, q)  # w >= 0: angle in [0, pi]
    v, w = q[..., :3], q[..., 3]
    n = torch.linalg.vector_norm(v, dim=-1)
    small = n < 1e-6 if R.dtype == torch.float32 else n < 1e-12
    scale = torch.where(small, 2.0 / w, 2.0 * torch.atan2(n, w) / torch.where(small, one, n))
    return v * scale[..., None]


def rotation_angle_between(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations, in degrees, ``(..., 3, 3) x2 -> (...,)`` in [0, 180].

    ``atan2(|vee(skew part of R1^T R2)|, (tr(R1^T R2) - 1) / 2)``: accurate at small and large
    angles (unlike acos of the trace).
    """
    Rr = R1.transpose(-1, -2) @ R2
    tr = Rr.diagonal(dim1=-2, dim2=-1).sum(-1)
    v = torch.stack(
        [
            Rr[..., 2, 1] - Rr[..., 1, 2],
            Rr[..., 0, 2] - Rr[..., 2, 0],
            Rr[..., 1, 0] - Rr[..., 0, 1],
        ],
        dim=-1,
    )
    s = 0.5 * torch.linalg.vector_norm(v, dim=-1)
    c = 0.5 * (tr - 1)
    return torch.rad2deg(torch.atan2(s, c))


def random_rotations(
    n: int,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``n`` rotations uniform on SO(3): ``(n, 3, 3)``.

    Shoemake's uniform unit quaternions from three uniforms per rotation (``u``, then the
    angles ``a``, ``b``: ``q = (sqrt(1 - u) sin a, sqrt(1 - u) cos a, sqrt(u) sin b, sqrt(u)
    cos b)``), converted to matrices; ``device`` defaults to the generator's device.
    """
    if device is None:
        device = generator.device
    u = torch.rand(n, dtype=dtype, device=device, generator=generator)
    a = (2.0 * math.pi) * torch.rand(n, dtype=dtype, device=device, generator=generator)
    b = (2.0 * math.pi) * torch.rand(n, dtype=dtype, device=device, generator=generator)
    r1, r2 = torch.sqrt(1.0 - u), torch.sqrt(u)
    x, y, z, w = r1 * torch.sin(a), r1 * torch.cos(a), r2 * torch.sin(b), r2 * torch.cos(b)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
