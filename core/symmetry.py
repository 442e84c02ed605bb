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

from core.bop import ObjectInfo


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the unit ``axis`` (3,) (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * (Kx @ Kx)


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
        for i in range(n):
            T = np.eye(4)
            T[:3, :3] = rotation_about_axis(axis, i * 2.0 * math.pi / n)
            T[:3, 3] = offset - T[:3, :3] @ offset
            cont.append(T)
    return np.stack([c @ d for d in disc for c in cont])


def symmetric_point_distance(
    pred_obj: torch.Tensor, true_obj: torch.Tensor, syms: torch.Tensor
) -> torch.Tensor:
    """Symmetry-aware distance between object points: min over S of |pred - S true|.

    Args:
        pred_obj: (..., 3) points in the object frame, mm.
        true_obj: (..., 3) true points in the object frame, mm (broadcastable to ``pred_obj``).
        syms: (S, 4, 4) symmetry transforms (``symmetry_transforms``), identity included.

    Returns:
        (...,) distances in mm.
    """
    syms = syms.to(pred_obj)
    moved = torch.einsum("sij,...j->...si", syms[:, :3, :3], true_obj) + syms[:, :3, 3]
    return (moved - pred_obj.unsqueeze(-2)).norm(dim=-1).amin(dim=-1)
