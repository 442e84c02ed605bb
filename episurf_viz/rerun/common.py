"""Small helpers every rerun stage file shares (conversions into rerun's conventions).

Our pixel convention puts the centre of the top-left pixel at (0, 0); rerun puts it at
(0.5, 0.5), so every 2D position is logged shifted by +0.5 px and the pinholes' principal
points likewise (:func:`rr_px`, :func:`rr_K`): an overlay sits exactly on its pixel.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.view.scene import SceneView


def rr_px(p: np.ndarray) -> np.ndarray:
    """Our pixel coordinates (centre of the top-left pixel at 0) -> rerun's (at 0.5)."""
    return np.asarray(p, dtype=np.float32) + np.float32(0.5)


def rr_K(K: np.ndarray) -> np.ndarray:
    """Intrinsics in our pixel convention -> rerun's (principal point + 0.5 px)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] += 0.5 * K[2, 2]
    K[1, 2] += 0.5 * K[2, 2]
    return K


def transform(T: np.ndarray) -> rr.Transform3D:
    """A 4x4 ``parent_T_child`` as a rerun Transform3D (parent from child)."""
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def transform_columns(poses: np.ndarray) -> rr.ComponentColumnList:
    """(N, 4, 4) ``parent_T_child`` poses as Transform3D columns."""
    return rr.Transform3D.columns(translation=poses[:, :3, 3], mat3x3=poses[:, :3, :3])


def mesh(scene: SceneView, color: tuple[int, ...]) -> rr.Mesh3D:
    """The object mesh (object frame, mm) in one colour (RGB or RGBA)."""
    return rr.Mesh3D(
        vertex_positions=scene.verts,
        triangle_indices=scene.faces,
        vertex_normals=scene.normals,
        albedo_factor=color,
    )


def empty2d() -> np.ndarray:
    return np.zeros((0, 2), dtype=np.float32)


def scalar_series(
    rec: rr.RecordingStream,
    path: str,
    name: str,
    indexes: list,
    values: np.ndarray,
    color: tuple[int, int, int],
) -> None:
    """A named, coloured scalar series logged as one column over ``indexes``."""
    rec.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)
    vals = np.asarray(values, dtype=np.float64)
    rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=vals))


def radius(scene: SceneView) -> float:
    """The base point radius of 3D markers, mm."""
    return 0.004 * scene.diameter


def pose_track(
    rec: rr.RecordingStream,
    path: str,
    timeline: str,
    poses: np.ndarray,
    scene: SceneView,
    color: tuple[int, ...],
) -> list[rr.TimeColumn]:
    """A ghost mesh at ``path/mesh`` that follows ``poses`` (N, 4, 4) along ``timeline``
    (sequence 0 .. N-1); returns the timeline's index column for the series beside it."""
    steps = [rr.TimeColumn(timeline, sequence=np.arange(len(poses)))]
    rec.set_time(timeline, sequence=0)
    rec.log(entities.mesh_of(path), mesh(scene, color))
    rec.reset_time()
    rec.send_columns(path, indexes=steps, columns=transform_columns(poses))
    return steps
