"""viser: the Detections panel and stage of a linked-set run
(:mod:`episurf_viz.view.detections`): each group image's outline and detection boxes as line
segments on that camera's image plane in 3D (coloured by status), the set's projected boxes,
each member's single-view estimate as a ghost mesh, the set's links as lines between those
estimates, and the unlinked detections with their reasons as markdown."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from episurf_viz.view import style
from episurf_viz.view.detections import DetectionsView, unlinked_markdown
from episurf_viz.viser.common import LINE_KW, pose_kw
from episurf_viz.viser.context import PanelContext

#: the image planes' depth, as a fraction of each camera's distance to the set's pose.
PLANE_FRACTION = 0.8
FRAME = "/stage_detections"


def box_segments(boxes: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray, z: float):
    """(B, 4) boxes (left, top, right, bottom) px -> (4 B, 2, 3) world segments, mm: each
    box's four edges on the plane at depth ``z`` (mm) of the camera ``K`` (3, 3),
    ``world_T_cam`` (4, 4)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    l, t, r, bo = b.T
    corners = np.stack(
        [np.stack([l, t], -1), np.stack([r, t], -1), np.stack([r, bo], -1), np.stack([l, bo], -1)],
        axis=1,
    )  # (B, 4, 2)
    uv1 = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], axis=-1)
    cam = z * uv1 @ np.linalg.inv(K).T  # (B, 4, 3) camera frame, mm
    world = cam @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
    return np.stack([world, np.roll(world, -1, axis=1)], axis=2).reshape(-1, 2, 3)


def plane_depths(dv: DetectionsView) -> np.ndarray:
    """(V,) the depth of each group image's plane: :data:`PLANE_FRACTION` of the distance
    from its camera to the set's pose, mm."""
    centre = dv.set_world_T_obj[:3, 3]
    return np.array(
        [PLANE_FRACTION * np.linalg.norm(g.world_T_cam[:3, 3] - centre) for g in dv.images]
    )


@dataclass
class DetectionsHandles:
    """The stage's frame; per group image its outline, detection boxes (None without any)
    and projected box (None without one); the ghosts by box position; the links (None
    without any); the unlinked detections' markdown."""

    frame: viser.FrameHandle
    outlines: list[viser.LineSegmentsHandle]
    boxes: list[viser.LineSegmentsHandle | None]
    projected: list[viser.LineSegmentsHandle | None]
    ghosts: dict[int, viser.MeshHandle]
    links: viser.LineSegmentsHandle | None
    text: viser.GuiMarkdownHandle


def _segments(sc: viser.SceneApi, name: str, segs: np.ndarray, colors: np.ndarray):
    """Line segments (N, 2, 3) mm, one (N, 3) uint8 colour each."""
    cols = np.broadcast_to(np.asarray(colors, np.uint8).reshape(-1, 1, 3), segs.shape).copy()
    return sc.add_line_segments(name, points=segs.astype(np.float32), colors=cols, **LINE_KW)


class DetectionsPanel:
    """The Detections panel (only for a linked-set run: ``ctx.vm.detections``)."""

    def __init__(self, ctx: PanelContext):
        dv = ctx.vm.detections
        assert dv is not None, "the Detections panel needs a linked-set run"
        sc = ctx.scene
        frame = sc.add_frame(FRAME, show_axes=False, visible=False)
        outlines, boxes, projected = [], [], []
        for k, (img, z) in enumerate(zip(dv.images, plane_depths(dv), strict=True)):
            h, w = img.rgb.shape[:2]
            whole = box_segments(np.array([[0, 0, w, h]]), img.K, img.world_T_cam, z)
            outlines.append(
                _segments(sc, f"{FRAME}/v{k}/outline", whole, np.array(style.FRUSTUM_COLOR))
            )
            mine = [b for b in dv.boxes if b.im_id == img.im_id]
            segs = box_segments(np.array([b.box for b in mine]), img.K, img.world_T_cam, z)
            cols = np.repeat(np.array([b.color for b in mine], np.uint8).reshape(-1, 3), 4, 0)
            boxes.append(_segments(sc, f"{FRAME}/v{k}/boxes", segs, cols) if mine else None)
            proj = dv.projected.get(img.im_id)
            projected.append(
                None
                if proj is None
                else _segments(
                    sc,
                    f"{FRAME}/v{k}/projected",
                    box_segments(proj[None], img.K, img.world_T_cam, z),
                    np.array(style.DET_PROJECTED_COLOR),
                )
            )
        self.handles = DetectionsHandles(
            frame=frame,
            outlines=outlines,
            boxes=boxes,
            projected=projected,
            ghosts=self._ghosts(ctx, dv),
            links=self._links(sc, dv),
            text=ctx.gui.add_markdown(unlinked_markdown(dv)),
        )

    @staticmethod
    def _ghosts(ctx: PanelContext, dv: DetectionsView) -> dict[int, viser.MeshHandle]:
        vs = ctx.vm.scene
        return {
            pos: ctx.scene.add_mesh_simple(
                f"{FRAME}/ghost_{pos}",
                vertices=vs.verts,
                faces=vs.faces,
                color=style.DET_GHOST_COLOR,
                opacity=0.5,
                **pose_kw(T),
            )
            for pos, T in dv.ghosts.items()
        }

    @staticmethod
    def _links(sc: viser.SceneApi, dv: DetectionsView) -> viser.LineSegmentsHandle | None:
        if not len(dv.links):
            return None
        centre = {p: T[:3, 3] for p, T in dv.ghosts.items()}
        segs = np.array([[centre[int(a)], centre[int(b)]] for a, b in dv.links])
        return _segments(sc, f"{FRAME}/links", segs, np.array(style.DET_LINK_COLOR))

    def show(self, visible: bool) -> None:
        """Show or hide the stage's 3D nodes."""
        self.handles.frame.visible = bool(visible)
