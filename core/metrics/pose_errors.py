"""Symmetry-aware pose errors (BOP semantics): MSSD, MSPD, rotation and translation errors."""

from __future__ import annotations

import math

import numpy as np
import torch

from core.geometry import project, rotation_angle_between, transform_points


def _sym_poses(T_gt: torch.Tensor, syms: torch.Tensor) -> torch.Tensor:
    """(S, 4, 4) GT poses composed with every symmetry: T_gt @ S."""
    return T_gt.to(torch.float64) @ syms.to(T_gt.device, torch.float64)


def _max_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``max_p |a[..., p] - b[..., p]|`` of coordinate-major points a, b (k, ..., P)
    (broadcast): ``sqrt`` of the largest sum of squared coordinate differences (the largest
    distance, as ``sqrt`` is monotonic), one coordinate plane at a time (3x faster than a
    norm over a trailing axis of 3)."""
    d = (a[0] - b[0]).square_()
    for c in range(1, a.shape[0]):
        d += (a[c] - b[c]).square_()
    return d.amax(dim=-1).sqrt_()


def _pair_max_distance(
    est: torch.Tensor, gt: torch.Tensor, h: torch.Tensor, s: torch.Tensor, budget: int
) -> torch.Tensor:
    """``max_p |est[:, h_i, p] - gt[:, s_i, p]|`` for index pairs (N,), (N,) -> (N,) of
    coordinate-major points est (k, H, P), gt (k, S, P), gathered in pieces of about
    ``budget`` elements."""
    step = max(1, budget // (est.shape[0] * est.shape[2]))
    out = [
        _max_distance(est[:, hi], gt[:, si])
        for hi, si in zip(h.split(step), s.split(step), strict=True)
    ]
    return torch.cat(out) if out else est.new_zeros(0)


def _all_max_distance(est: torch.Tensor, gt: torch.Tensor, budget: int) -> torch.Tensor:
    """``max_p |est[:, h, p] - gt[:, s, p]|`` for all pairs: (H, S), of coordinate-major
    points est (k, H, P), gt (k, S, P), in pieces of ``budget``."""
    step = max(1, budget // (gt.shape[1] * est.shape[0] * est.shape[2]))
    return torch.cat([_max_distance(e[:, :, None], gt[:, None]) for e in est.split(step, dim=1)])


def min_max_distance(
    est: torch.Tensor, gt: torch.Tensor, probe: int = 48, budget: int = 1 << 18
) -> tuple[torch.Tensor, torch.Tensor]:
    """``min_s max_p |est[h, p] - gt[s, p]|`` and its argmin, exactly, without all H x S x P.

    The maximum over an evenly spaced subset of ``probe`` points is a lower bound of the
    maximum over all points. Per estimate, the full maximum at the symmetry with the lowest
    bound is an upper bound of the minimum; only the symmetries whose lower bound is below it
    can win, and only those are evaluated in full (for a continuous symmetry, a small band of
    angles). Used from 32 symmetries on (below, the full search is cheaper). The result
    equals the full search's (the same per-point distances; ties go to the lowest index, as
    ``min`` does).

    Args:
        est: (H, P, k) estimated points (k = 3: mm; k = 2: px); gt: (S, P, k) the GT points
            under each symmetry.
        probe: points in the lower bound; budget: elements per piece of work (2 MB of
            float64 that stay in cache: 1.7x faster than 32 MB pieces).

    Returns:
        (H,) minima and (H,) the index of the symmetry attaining them.
    """
    H, P, _ = est.shape
    S = gt.shape[0]
    est, gt = est.permute(2, 0, 1).contiguous(), gt.permute(2, 0, 1).contiguous()  # (k, ., P)
    if S < 32 or P <= 2 * probe or H == 0:  # few symmetries: the full search is cheaper
        return _all_max_distance(est, gt, budget).min(dim=-1)
    idx = torch.linspace(0, P - 1, probe, device=est.device).round().long()
    lower = _all_max_distance(est[..., idx], gt[..., idx], budget)  # (H, S)
    rows = torch.arange(H, device=est.device)
    first = lower.argmin(dim=-1)
    upper = _pair_max_distance(est, gt, rows, first, budget)  # (H,)
    # rounding margin: the subset's distances are the full run's, but computed apart
    cand = lower <= upper[:, None] * (1 + 1e-12) + 1e-12
    cand[rows, first] = False
    h, s = cand.nonzero(as_tuple=True)
    full = torch.full((H, S), math.inf, dtype=est.dtype, device=est.device)
    full[rows, first] = upper
    full[h, s] = _pair_max_distance(est, gt, h, s, budget)
    return full.min(dim=-1)


def _coordinate_major(x: torch.Tensor) -> torch.Tensor:
    """``x`` (S, P, k) as a view of coordinate-major memory (k, S, P), the layout
    :func:`min_max_distance` reads (so that it copies nothing)."""
    return x.permute(2, 0, 1).contiguous().permute(1, 2, 0)


def symmetric_points(T_gt: torch.Tensor, pts: torch.Tensor, syms: torch.Tensor) -> torch.Tensor:
    """(S, P, 3) float64 model points ``pts`` (P, 3) at the GT pose ``T_gt`` (4, 4) composed
    with each symmetry (S, 4, 4): the GT side of :func:`mssd`, for callers that score several
    estimates against one GT at different times."""
    pts = pts.to(T_gt.device, torch.float64)
    return _coordinate_major(transform_points(_sym_poses(T_gt, syms), pts))


def symmetric_pixels(K: torch.Tensor, gt_points: torch.Tensor) -> torch.Tensor:
    """(S, P, 2) projections with intrinsics ``K`` (3, 3) of :func:`symmetric_points` (in
    the camera frame): the GT side of :func:`mspd`."""
    return _coordinate_major(project(K.to(torch.float64), gt_points))


def mssd(
    T_est: torch.Tensor,
    T_gt: torch.Tensor,
    pts: torch.Tensor,
    syms: torch.Tensor,
    gt_points: torch.Tensor | None = None,
):
    """Maximum symmetry-aware surface distance, mm.

    ``min_S max_x |T_est x - T_gt S x|`` over model points x.

    Args:
        T_est: (H, 4, 4) estimates; T_gt: (4, 4) GT (same frame, e.g. world_T_obj).
        pts: (P, 3) model points (BOP: the mesh vertices), mm.
        syms: (S, 4, 4) symmetry transforms, identity included.
        gt_points: :func:`symmetric_points` of (T_gt, pts, syms), if already computed.

    Returns:
        (H,) errors and (H,) index of the best symmetry.
    """
    pts = pts.to(T_est.device, torch.float64)
    gt = symmetric_points(T_gt, pts, syms) if gt_points is None else gt_points  # (S, P, 3)
    est = transform_points(T_est.to(torch.float64), pts)  # (H, P, 3)
    return min_max_distance(est, gt)


def mspd(
    cam_T_obj_est: torch.Tensor,
    cam_T_obj_gt: torch.Tensor,
    K: torch.Tensor,
    pts: torch.Tensor,
    syms: torch.Tensor,
    image_width: int,
    gt_pixels: torch.Tensor | None = None,
) -> torch.Tensor:
    """Maximum symmetry-aware projection distance, px scaled by 640 / image width.

    Args:
        cam_T_obj_est: (H, 4, 4); cam_T_obj_gt: (4, 4); K: (3, 3) image intrinsics.
        gt_pixels: :func:`symmetric_pixels` of the GT, if already computed.

    Returns:
        (H,) errors.
    """
    pts = pts.to(cam_T_obj_est.device, torch.float64)
    K = K.to(torch.float64)
    if gt_pixels is None:  # (S, P, 2)
        gt_pixels = symmetric_pixels(K, symmetric_points(cam_T_obj_gt, pts, syms))
    est = project(K, transform_points(cam_T_obj_est.to(torch.float64), pts))  # (H, P, 2)
    return min_max_distance(est, gt_pixels)[0] * (640.0 / image_width)


def rt_errors(T_est: torch.Tensor, T_gt: torch.Tensor, syms: torch.Tensor, sym_index: torch.Tensor):
    """Rotation (deg) and translation (mm) errors against the GT composed with given symmetries.

    Args:
        T_est: (H, 4, 4); T_gt: (4, 4); syms: (S, 4, 4); sym_index: (H,) e.g. from :func:`mssd`.
    """
    G = _sym_poses(T_gt, syms)[sym_index]
    T_est = T_est.to(torch.float64)
    rot = rotation_angle_between(T_est[:, :3, :3], G[:, :3, :3])
    trans = (T_est[:, :3, 3] - G[:, :3, 3]).norm(dim=-1)
    return rot, trans


# --------------------------------------------------------------------------- VSD


def _ray_lengths(shape: tuple[int, ...], K: np.ndarray) -> np.ndarray:
    """(H, W) length of each pixel's ray per unit of depth, ``|K^-1 (x, y, 1)|``."""
    h, w = shape
    xs = (np.arange(w) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h) - K[1, 2]) / K[1, 1]
    return np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP'19 visibility: model pixels not behind the test surface (or without test depth)."""
    return (dist_model > 0) & ((dist_model - dist_test <= delta) | (dist_test == 0))


def vsd(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    delta: float,
    taus: np.ndarray,
    diameter: float | None = None,
) -> np.ndarray:
    """Visible surface discrepancy (BOP'19), one error per tau.

    Args:
        depth_est, depth_gt: (H, W) depth renders of the model at the estimated / GT pose
            (mm, 0 = background).
        depth_test: (H, W) the test image's depth, mm (0 = missing).
        K: (3, 3) intrinsics of the image.
        delta: visibility tolerance, mm (T-LESS: 15).
        taus: (T,) misalignment tolerances (relative to ``diameter`` when given, else mm).
        diameter: object diameter, mm, to normalise distances by (BOP'19 does).

    Returns:
        (T,) errors in [0, 1].
    """
    rays = _ray_lengths(depth_test.shape, K)  # depth -> distance along the ray, the 3 images
    d_test, d_gt, d_est = depth_test * rays, depth_gt * rays, depth_est * rays
    visib_gt = _visible(d_test, d_gt, delta)
    visib_est = _visible(d_test, d_est, delta) | (visib_gt & (d_est > 0))
    inter = visib_gt & visib_est
    union = int((visib_gt | visib_est).sum())
    taus = np.asarray(taus, dtype=np.float64)
    if union == 0:
        return np.ones(len(taus))
    dists = np.abs(d_gt[inter] - d_est[inter])
    if diameter is not None:
        dists = dists / diameter
    outside = union - int(inter.sum())
    costs = (dists[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + outside) / union
