"""Batched P3P (Grunert's solution, as reviewed by Haralick et al. 1994), vectorised in torch.

For B triplets of 2D-3D correspondences the distances along the three bearing
rays solve a quartic; its roots come from the eigenvalues of the companion
matrix (batched ``torch.linalg.eigvals``), each real root gives one candidate
pose, found by aligning the object points to the recovered camera points
(Kabsch). Up to 4 poses per triplet; candidates that are complex, behind the
camera or inconsistent (law-of-cosines residual) are flagged invalid.
"""

from __future__ import annotations

import torch

from core.geometry import kabsch


def p3p(bearings: torch.Tensor, pts_obj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera poses from three bearing rays and three object points.

    Args:
        bearings: (B, 3, 3) unit ray directions in the camera frame (rows: the 3 points).
        pts_obj: (B, 3, 3) object points, mm.

    Returns:
        cam_T_obj (B, 4, 4, 4) float64 (4 candidates per triplet) and valid (B, 4) bool.
    """
    j = bearings.to(torch.float64)
    p = pts_obj.to(torch.float64)
    B = j.shape[0]
    a2 = ((p[:, 1] - p[:, 2]) ** 2).sum(-1)
    b2 = ((p[:, 0] - p[:, 2]) ** 2).sum(-1)
    c2 = ((p[:, 0] - p[:, 1]) ** 2).sum(-1)
    ca = (j[:, 1] * j[:, 2]).sum(-1)
    cb = (j[:, 0] * j[:, 2]).sum(-1)
    cg = (j[:, 0] * j[:, 1]).sum(-1)
    b2s = b2.clamp_min(1e-12)
    amc = (a2 - c2) / b2s
    apc = (a2 + c2) / b2s
    A4 = (amc - 1) ** 2 - 4 * c2 / b2s * ca**2
    A3 = 4 * (amc * (1 - amc) * cb - (1 - apc) * ca * cg + 2 * c2 / b2s * ca**2 * cb)
    A2 = 2 * (
        amc**2
        - 1
        + 2 * amc**2 * cb**2
        + 2 * (b2 - c2) / b2s * ca**2
        - 4 * apc * ca * cb * cg
        + 2 * (b2 - a2) / b2s * cg**2
    )
    A1 = 4 * (-amc * (1 + amc) * cb + 2 * a2 / b2s * cg**2 * cb - (1 - apc) * ca * cg)
    A0 = (1 + amc) ** 2 - 4 * a2 / b2s * cg**2
    lead = torch.where(A4.abs() > 1e-12, A4, torch.full_like(A4, 1e-12))
    comp = torch.zeros(B, 4, 4, dtype=torch.float64, device=j.device)
    comp[:, 0] = -torch.stack([A3, A2, A1, A0], -1) / lead[:, None]
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
    roots = torch.linalg.eigvals(comp)  # (B, 4) complex
    v = roots.real
    real = roots.imag.abs() < 1e-6 * (1 + roots.real.abs())
    den = 2 * (cg[:, None] - v * ca[:, None])
    u = ((amc[:, None] - 1) * v**2 - 2 * amc[:, None] * cb[:, None] * v + 1 + amc[:, None]) / (
        torch.where(den.abs() > 1e-12, den, torch.full_like(den, 1e-12))
    )
    s1_sq = b2[:, None] / (1 + v**2 - 2 * v * cb[:, None]).clamp_min(1e-12)
    s1 = s1_sq.sqrt()
    s = torch.stack([s1, u * s1, v * s1], dim=-1)  # (B, 4, 3) distances
    X = s[..., None] * j[:, None]  # (B, 4, 3, 3) camera points
    # consistency: the recovered triangle has the object triangle's side lengths
    d_cam = torch.stack(
        [
            (X[..., 1, :] - X[..., 2, :]).norm(dim=-1),
            (X[..., 0, :] - X[..., 2, :]).norm(dim=-1),
            (X[..., 0, :] - X[..., 1, :]).norm(dim=-1),
        ],
        -1,
    )
    d_obj = torch.stack([a2, b2, c2], -1).sqrt()[:, None]
    consistent = (d_cam - d_obj).abs().amax(-1) < 1e-3 * d_obj.amax(-1).clamp_min(1e-9)
    valid = real & (u > 0) & (v > 0) & consistent & torch.isfinite(s).all(-1)
    T = kabsch(p[:, None].expand(B, 4, 3, 3), X)
    return T, valid
