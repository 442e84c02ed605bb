"""Projecting object points into an image (numpy): the pixels of mesh points under a pose."""

from __future__ import annotations

import numpy as np
import trimesh


def outline_points(mesh: trimesh.Trimesh) -> np.ndarray:
    """(M, 3) points whose projections bound the mesh's: its convex hull's vertices (for
    meshes of over 2,000 vertices; the mesh's own vertices otherwise), mm."""
    return np.asarray(mesh.convex_hull.vertices if len(mesh.vertices) > 2000 else mesh.vertices)


def project_points(
    pts_obj: np.ndarray, cam_T_obj: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Object points (N, 3) mm -> their pixels (N, 2) under ``cam_T_obj`` (4, 4) and ``K``
    (3, 3), and their depths (N,) mm (check them: a point at depth <= 0 has no pixel)."""
    pts = pts_obj @ cam_T_obj[:3, :3].T + cam_T_obj[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pts @ K.T)[:, :2] / pts[:, 2:3]
    return uv, pts[:, 2]
