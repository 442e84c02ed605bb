"""Object symmetry transformations with the BOP toolkit's semantics.

The set of symmetries of an object is the identity, each listed discrete
symmetry and each continuous symmetry discretised into ``ceil(pi / step)``
rotations about its axis through its offset; the full set is every
discretised continuous rotation composed with every discrete entry.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from core.data.bop import ObjectInfo
from core.geometry import broadcast_shapes


def rotation_about_axis(axis: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations by ``angle`` radians (a scalar or an array (...)) about the
    ``axis`` (3,) (normalised here; Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    ang = np.asarray(angle, dtype=np.float64)[..., None, None]
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * (Kx @ Kx)


def _continuous_steps(axis: np.ndarray, offset: np.ndarray, n: int) -> np.ndarray:
    """(n, 4, 4) rotations by ``2 pi i / n`` about the line through ``offset`` along
    ``axis`` (mm), i = 0 .. n - 1: a continuous symmetry discretised."""
    C = np.zeros((n, 4, 4))
    C[:, :3, :3] = rotation_about_axis(axis, np.arange(n) * 2.0 * math.pi / n)
    C[:, :3, 3] = offset - C[:, :3, :3] @ np.asarray(offset, dtype=np.float64)
    C[:, 3, 3] = 1.0
    return C


def symmetry_transforms(info: ObjectInfo, max_step: float = 0.01) -> np.ndarray:
    """All symmetry transformations ``obj_T_obj`` of an object, identity first.

    Args:
        info: the object's ``models_info.json`` entry.
        max_step: continuous symmetries are discretised into ``ceil(pi / max_step)`` steps
            (BOP: 0.01, i.e. 315 rotations).

    Returns:
        (S, 4, 4) float64 transforms; S = (1 + #discrete) * (#steps if continuous else 1).
    """
    disc = [np.eye(4)] + [np.asarray(s, dtype=np.float64) for s in info.symmetries_discrete]
    cont = [] if info.symmetries_continuous else [np.eye(4)]
    n = int(math.ceil(math.pi / max_step))
    for axis, offset in info.symmetries_continuous:
        cont.extend(_continuous_steps(np.asarray(axis), np.asarray(offset, dtype=np.float64), n))
    return np.stack([c @ d for d in disc for c in cont])


def continuous_structure(syms: np.ndarray | torch.Tensor) -> tuple | None:
    """The block structure of a :func:`symmetry_transforms` set with one continuous symmetry.

    ``symmetry_transforms`` orders the set as ``C_i @ D_b`` for each discrete entry ``D_b``
    (identity first) and each step ``i`` of the continuous rotation ``C_i`` (by ``i 2 pi / n``
    about ``axis`` through ``offset``). The structure is recovered from the transforms
    themselves and checked against all of them (1e-9), so any other set gives None.

    Returns:
        ``(axis (3,), offset (3,), n)`` float64 numpy, or None (no single continuous
        symmetry, or fewer than 8 steps).
    """
    T = np.asarray(syms.detach().cpu() if isinstance(syms, torch.Tensor) else syms, np.float64)
    S = len(T)
    if S < 8 or not np.allclose(T[0], np.eye(4), atol=1e-9):
        return None
    R1, t1 = T[1, :3, :3], T[1, :3, 3]
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R1) - 1) / 2)))
    if angle < 1e-6:
        return None
    n = int(round(2 * math.pi / angle))
    if n < 8 or S % n:
        return None
    axis = np.array([R1[2, 1] - R1[1, 2], R1[0, 2] - R1[2, 0], R1[1, 0] - R1[0, 1]])
    axis /= np.linalg.norm(axis)
    offset = np.linalg.lstsq(np.eye(3) - R1, t1, rcond=None)[0]  # a point on the axis
    C = _continuous_steps(axis, offset, n)
    rebuilt = np.einsum("iab,dbc->diac", C, T[::n]).reshape(S, 4, 4)
    if not np.allclose(rebuilt, T, atol=1e-9 * max(1.0, float(np.abs(T[:, :3, 3]).max()))):
        return None
    return axis, offset, n


def symmetric_point_distance(
    pred_obj: torch.Tensor, true_obj: torch.Tensor, syms: torch.Tensor
) -> torch.Tensor:
    """Symmetry-aware distance between object points: min over S of |pred - S true|.

    With one continuous symmetry (:func:`continuous_structure`) the minimum is found without
    trying all S transforms: per discrete entry, ``|pred - C_theta D true|^2`` is a sinusoid in
    the angle, whose continuous minimiser ``theta*`` has a closed form; the discrete minimum
    is at one of the two grid angles around ``theta*``, so only those 2 x #discrete
    transforms are evaluated (the same minimum, to rounding; tested against the full search).

    Args:
        pred_obj: (..., 3) points in the object frame, mm.
        true_obj: (..., 3) true points in the object frame, mm (broadcastable to ``pred_obj``).
        syms: (S, 4, 4) symmetry transforms (``symmetry_transforms``), identity included.

    Returns:
        (...,) distances in mm.
    """
    structure = continuous_structure(syms) if len(syms) >= 32 else None  # few: search all
    syms = syms.to(pred_obj)
    if structure is not None:
        return _continuous_point_distance(pred_obj, true_obj, syms, *structure)
    moved = torch.einsum("sij,...j->...si", syms[:, :3, :3], true_obj) + syms[:, :3, 3]
    return (moved - pred_obj.unsqueeze(-2)).norm(dim=-1).amin(dim=-1)


def _continuous_point_distance(
    pred: torch.Tensor,
    true: torch.Tensor,
    syms: torch.Tensor,
    axis: np.ndarray,
    offset: np.ndarray,
    n: int,
) -> torch.Tensor:
    """:func:`symmetric_point_distance` for ``syms`` with ``continuous_structure`` (axis,
    offset, n): per discrete block, only the two grid angles around the closed-form optimum."""
    shape = broadcast_shapes(pred.shape, true.shape)
    a = pred.expand(shape).reshape(-1, 3)
    b = true.to(pred).expand(shape).reshape(-1, 3)
    k = torch.as_tensor(axis, dtype=pred.dtype, device=pred.device)
    o = torch.as_tensor(offset, dtype=pred.dtype, device=pred.device)
    D = syms[::n]  # (B, 4, 4) the discrete entries (C_0 = identity)
    q = b @ D[:, :3, :3].transpose(1, 2) + D[:, None, :3, 3] - o  # (B, M, 3): D b - o
    ao = a - o  # (M, 3)
    kq, ka = q @ k, ao @ k  # (B, M), (M,)
    cos_part = (q * ao).sum(-1) - kq * ka
    sin_part = (torch.linalg.cross(k.expand_as(q), q) * ao).sum(-1)
    theta = torch.atan2(sin_part, cos_part) % (2 * math.pi)  # maximises a . C_theta q
    j = torch.floor(theta * (n / (2 * math.pi))).long() % n  # (B, M)
    blocks = torch.arange(len(D), device=pred.device)[:, None] * n
    cand = torch.cat([blocks + j, blocks + (j + 1) % n]).T  # (M, 2B) indices into syms
    moved = torch.einsum("msij,mj->msi", syms[cand, :3, :3], b) + syms[cand, :3, 3]
    return (moved - a[:, None]).norm(dim=-1).amin(dim=-1).reshape(shape[:-1])
