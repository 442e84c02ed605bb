"""What every viser panel shares: the stages, the Stage buttons and the layers; poses of scene
nodes; in-place point and line updates; the object ghost; definitions as markdown.

Poses are ``world_T_obj`` (or any ``parent_T_child``) 4x4 matrices in mm; a viser node
takes them as ``wxyz`` + ``position`` (:func:`pose_kw`, :func:`set_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from viser.transforms import SO3

from episurf_viz.view import STAGES, style
from episurf_viz.view.scene import SceneView

#: 3D stages (the view model's): each has a group of scene nodes (masks .. hypotheses) or
#: moves shared ones.
#: the Stage buttons: label -> the 3D stage it shows (Probe shows the draws stage).
PANELS = {
    "Masks": "masks",
    "Draw": "draws",
    "Probe": "draws",
    "Triplet": "triplets",
    "Hypothesis": "hypotheses",
    "Refinement": "refinement",
    "Result": "result",
}
#: the Stage button a 3D stage opens (the draws stage: Draw).
PANEL_OF_STAGE = {
    "masks": "Masks",
    "draws": "Draw",
    "triplets": "Triplet",
    "hypotheses": "Hypothesis",
    "refinement": "Refinement",
    "result": "Result",
}
#: the stages whose nodes hang under their own frame ``/stage_<name>``.
NODE_STAGES = STAGES[:4]
#: a linked-set run's first Stage button and its 3D stage (:mod:`.detections`).
DETECTIONS_PANEL, DETECTIONS_STAGE = "Detections", "detections"


def panels_for(linked: bool) -> dict[str, str]:
    """The Stage buttons of a run: :data:`PANELS`, after a Detections button for a
    linked-set run."""
    return {DETECTIONS_PANEL: DETECTIONS_STAGE, **PANELS} if linked else dict(PANELS)


@dataclass(frozen=True)
class Layer:
    """A Layers checkbox: ``label``, the stages whose view shows its node, and whether it
    starts ticked (``on``)."""

    label: str
    stages: tuple[str, ...]
    on: bool = True


#: the Layers checkboxes, by the node they show (a key of
#: :meth:`episurf_viz.viser.scene.SceneNodes.layer_nodes`). The x cloud starts off: in
#: Result it would hide the GT and estimate meshes, in Draw it lies on the object's surface
#: where p(c|u1) is drawn, in colours like the heat map's.
LAYERS = {
    "gt_mesh": Layer("GT mesh", ("masks", "triplets", "hypotheses", "refinement", "result")),
    "est_mesh": Layer("Estimate mesh", ("masks", "refinement", "result")),
    "cloud": Layer("Triangulated points (all x)", ("draws", "result"), on=False),
    "grid": Layer("Table grid", (DETECTIONS_STAGE, *STAGES)),
    "world": Layer("World frame", (DETECTIONS_STAGE, *STAGES)),
}

#: point clouds are sent as float32 (viser's float16 default rounds mm coordinates).
POINTS_KW: dict[str, Any] = {"point_shape": "circle", "precision": "float32"}
#: line widths in screen pixels (world-unit widths look fat at object scale).
LINE_KW: dict[str, Any] = {"thickness": 2.0, "thickness_units": "screen"}


def pose_kw(T: np.ndarray) -> dict[str, np.ndarray]:
    """``wxyz`` and ``position`` of a scene node at pose ``T`` (4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return {"wxyz": SO3.from_matrix(T[:3, :3]).wxyz, "position": T[:3, 3].copy()}


def pose_of_handle(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(4, 4) pose from a scene node's ``wxyz`` and ``position``."""
    T = np.eye(4)
    T[:3, :3] = SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    T[:3, 3] = position
    return T


def set_pose(handle: viser.SceneNodeHandle, T: np.ndarray) -> None:
    """Move a scene node to pose ``T`` (4, 4)."""
    kw = pose_kw(T)
    handle.wxyz = kw["wxyz"]
    handle.position = kw["position"]


def set_points(h: viser.PointCloudHandle, pts: np.ndarray, cols: np.ndarray) -> None:
    """Show points (N, 3) mm in colours (N, 3) or one (3,) uint8; hide the node if N = 0."""
    pts = np.asarray(pts, np.float32).reshape(-1, 3)
    if len(pts) == 0:
        h.visible = False
        return
    h.points = pts
    h.colors = np.asarray(cols, np.uint8).reshape(-1, 3)
    h.visible = True


def set_lines(h: viser.LineSegmentsHandle, segs: np.ndarray, cols: np.ndarray) -> None:
    """Show segments (N, 2, 3) mm in colours (N, 3) or one (3,) uint8; hide if N = 0."""
    segs = np.asarray(segs, np.float32).reshape(-1, 2, 3)
    if len(segs) == 0:
        h.visible = False
        return
    h.points = segs
    cols = np.asarray(cols, np.uint8)
    h.colors = np.broadcast_to(cols.reshape(-1, 1, 3), (len(segs), 2, 3)).copy()
    h.visible = True


def add_ghost(scene: viser.SceneApi, vs: SceneView, name: str) -> viser.MeshHandle:
    """A half-transparent orange copy of the object mesh (a pose under inspection)."""
    return scene.add_mesh_simple(
        name,
        vertices=vs.verts,
        faces=vs.faces,
        flat_shading=False,
        color=style.GHOST_COLOR,
        opacity=0.5,
    )


def definition_md(text: str) -> str:
    """A definition from core.trace as markdown (its first line bold, the rest as written)."""
    first, *rest = text.splitlines()
    return f"**{first}**  \n" + "\n".join(rest)
