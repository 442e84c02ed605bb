"""viser: the static scene (grid, frustums with their crops, meshes, the x cloud, one frame
per stage for its nodes), the masks stage's u1 samples, the Layers panel and the browser
camera views (the first view: :func:`episurf_viz.viser.geom.first_view`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from episurf_viz.view import style
from episurf_viz.view.scene import SceneView
from episurf_viz.viser.common import LAYERS, NODE_STAGES, POINTS_KW, pose_kw
from episurf_viz.viser.context import PanelContext
from episurf_viz.viser.geom import BrowserCamera, ViewGeom, first_view

#: the surface points the first view keeps unhidden (a subsample of the mesh's vertices).
_VISIBLE_POINTS = 400


@dataclass
class SceneNodes:
    """The nodes every stage shares.

    Attributes:
        grid, world: the table grid and the world frame.
        frustums, labels: one camera frustum (showing its crop) and one label per view.
        gt_mesh: the object at the GT pose (None without GT); ``est_mesh``: at the estimate
            (None while it runs).
        cloud: every valid triangulated x (None without draws).
        stage_frames: per stage of :data:`NODE_STAGES`, the frame its own nodes hang under.
        u1_samples: the masks stage's drawn u1s on the image planes (None without draws).
        rgb_images, mask_images: per view, the crop and its mask overlay, warped into the
            frustum's virtual camera; ``images``: which of the two the frustums show.
    """

    grid: viser.GridHandle
    world: viser.FrameHandle
    frustums: list[viser.CameraFrustumHandle]
    labels: list[viser.LabelHandle]
    gt_mesh: viser.MeshHandle | None
    est_mesh: viser.MeshHandle | None
    cloud: viser.PointCloudHandle | None
    stage_frames: dict[str, viser.FrameHandle]
    u1_samples: viser.PointCloudHandle | None
    rgb_images: list[np.ndarray]
    mask_images: list[np.ndarray]
    images: str = "rgb"

    def layer_nodes(self) -> dict[str, Any]:
        """The nodes the Layers checkboxes show, by :data:`LAYERS` key (None: absent)."""
        return {
            "gt_mesh": self.gt_mesh,
            "est_mesh": self.est_mesh,
            "cloud": self.cloud,
            "grid": self.grid,
            "world": self.world,
        }

    def show_stage(self, stage: str) -> None:
        """Show the own nodes of ``stage`` only; the frustums show the mask overlays in the
        masks stage and the crops elsewhere."""
        for name, frame in self.stage_frames.items():
            frame.visible = name == stage
        want = "masks" if stage == "masks" else "rgb"
        if self.images != want:
            imgs = self.mask_images if want == "masks" else self.rgb_images
            for fr, img in zip(self.frustums, imgs, strict=True):
                fr.image = img
            self.images = want

    def highlight_camera(self, view: int | None) -> None:
        """Draw the frustum of ``view`` in the u1 colour, the others in the frustum colour."""
        for i, fr in enumerate(self.frustums):
            fr.color = style.U1_COLOR if i == view else style.FRUSTUM_COLOR


def build_scene_nodes(ctx: PanelContext) -> SceneNodes:
    """Add the shared nodes (the frustums' click callbacks are the Probe panel's)."""
    sc, vs = ctx.scene, ctx.vm.scene
    sc.set_up_direction("+z")
    dist = float(max(c.distance for c in vs.cameras))
    extent = float(np.ceil(2.4 * dist / 100.0) * 100.0)
    grid = sc.add_grid(
        "/grid",
        width=extent,
        height=extent,
        plane="xy",
        cell_size=50.0,
        section_size=250.0,
        fade_distance=6.0 * dist,
    )
    world = sc.add_frame("/world", axes_length=0.6 * vs.diameter, axes_radius=0.012 * vs.diameter)
    rgb = [g.warp(c.rgb) for g, c in zip(ctx.geoms, vs.cameras, strict=True)]
    masks = [
        g.warp(style.mask_overlay(c.rgb, c.mask_prob)) if c.mask_prob is not None else img
        for g, c, img in zip(ctx.geoms, vs.cameras, rgb, strict=True)
    ]
    frustums, labels = [], []
    for g, img, cam in zip(ctx.geoms, rgb, vs.cameras, strict=True):
        fr = sc.add_camera_frustum(
            f"/cams/{g.index}",
            fov=g.fov,
            aspect=1.0,
            scale=g.frustum_scale,
            image=img,
            format="jpeg",
            jpeg_quality=90,
            **pose_kw(g.world_T_vcam),
            thickness=1.5,
            thickness_units="screen",
            color=style.FRUSTUM_COLOR,
        )
        frustums.append(fr)
        labels.append(
            sc.add_label(
                f"/cams/{g.index}/label", f"view {g.index} (im {cam.im_id})", font_screen_scale=0.8
            )
        )
    gt_mesh, est_mesh = _meshes(sc, vs)
    cloud = None
    if vs.n_u1:
        cloud = sc.add_point_cloud(
            "/cloud", vs.cloud, vs.cloud_colors, point_size=vs.diameter / 220.0, **POINTS_KW
        )
    frames = {
        st: sc.add_frame(f"/stage_{st}", show_axes=False, visible=False) for st in NODE_STAGES
    }
    return SceneNodes(
        grid=grid,
        world=world,
        frustums=frustums,
        labels=labels,
        gt_mesh=gt_mesh,
        est_mesh=est_mesh,
        cloud=cloud,
        stage_frames=frames,
        u1_samples=_u1_samples(ctx) if vs.n_u1 else None,
        rgb_images=rgb,
        mask_images=masks,
    )


def _meshes(
    sc: viser.SceneApi, vs: SceneView
) -> tuple[viser.MeshHandle | None, viser.MeshHandle | None]:
    """The object at the GT pose (green, half transparent; None without GT) and at the
    estimate (blue; None while the estimate runs)."""
    kw: dict[str, Any] = dict(vertices=vs.verts, faces=vs.faces, flat_shading=False)
    gt = None
    if vs.gt_pose is not None:
        gt = sc.add_mesh_simple(
            "/gt_mesh", color=style.GT_COLOR, opacity=0.45, **kw, **pose_kw(vs.gt_pose)
        )
    est = None
    if vs.est_pose is not None:
        est = sc.add_mesh_simple(
            "/est_mesh", color=style.EST_COLOR, opacity=0.9, **kw, **pose_kw(vs.est_pose)
        )
    return gt, est


def _u1_samples(ctx: PanelContext) -> viser.PointCloudHandle:
    """Every drawn u1 on its frustum's image plane (the masks stage)."""
    vs = ctx.vm.scene
    pts = np.concatenate(
        [g.plane_points(c.u1_pix) for g, c in zip(ctx.geoms, vs.cameras, strict=True)]
    )
    return ctx.scene.add_point_cloud(
        "/stage_masks/u1",
        points=pts.astype(np.float32),
        colors=style.U1_SAMPLES_COLOR,
        point_size=2.0 * ctx.pt_mark,
        **POINTS_KW,
    )


def set_initial_camera(server: viser.ViserServer, vs: SceneView, cam: BrowserCamera) -> None:
    """The camera a browser opens with (and its Reset View returns to): ``cam``, with near
    and far planes for the scene's scale (mm)."""
    ic = server.initial_camera
    ic.position = tuple(cam.position)
    ic.look_at = tuple(cam.look_at)
    ic.up = tuple(cam.up)
    ic.fov = cam.fov
    ic.near = max(1.0, 0.01 * vs.diameter)
    ic.far = 100.0 * max(c.distance for c in vs.cameras)


# --------------------------------------------------------------------------- camera views


def camera_view(vs: SceneView, geoms: list[ViewGeom], which: str = "first") -> BrowserCamera:
    """A browser camera view: "first" (the object and the cameras' images, the view a browser
    opens with: :func:`first_view`), "object" (close to the object) or "all" (every camera),
    the last two along the cameras' mean direction."""
    ref = vs.ref_pose
    surface = vs.verts[:: max(1, len(vs.verts) // _VISIBLE_POINTS)] @ ref[:3, :3].T + ref[:3, 3]
    first = first_view(vs.centre, vs.diameter / 2.0, surface, geoms)
    if which == "first":
        return first
    cams = np.array([c.world_T_cam[:3, 3] for c in vs.cameras])
    away = cams.mean(axis=0) - vs.centre
    away /= max(np.linalg.norm(away), 1e-9)
    d = {
        "object": 3.0 * vs.diameter,
        "all": 1.3 * float(np.linalg.norm(cams - vs.centre, axis=1).max()),
    }[which]
    return BrowserCamera(vs.centre + away * d, vs.centre.copy(), first.up, first.fov)


@dataclass
class LayersHandles:
    """The Layers folder: one checkbox per :data:`LAYERS` node (by its key) and the camera
    view buttons (by view name)."""

    checkboxes: dict[str, viser.GuiCheckboxHandle]
    views: dict[str, viser.GuiButtonHandle]


class LayersPanel:
    """The Layers folder: which shared nodes show (per stage), and the camera view buttons.

    ``look(which)`` moves the browsers' cameras to :func:`camera_view` ``which``."""

    _VIEWS = (
        ("first", "View: object and cameras", viser.Icon.FOCUS_2),
        ("object", "View: the object", viser.Icon.ZOOM_IN),
        ("all", "View: all cameras", viser.Icon.CAMERA),
    )

    def __init__(self, ctx: PanelContext, nodes: SceneNodes, look: Callable[[str], None]):
        self.nodes = nodes
        self.stage = "result"
        present = nodes.layer_nodes()
        gui = ctx.gui
        boxes, views = {}, {}
        with gui.add_folder("Layers", expand_by_default=False):
            for name, layer in LAYERS.items():
                box = gui.add_checkbox(layer.label, layer.on, disabled=present[name] is None)
                box.on_update(ctx.guard.locked(lambda: self.apply(self.stage)))
                boxes[name] = box
            for which, label, icon in self._VIEWS:
                views[which] = gui.add_button(label, icon=icon)
                views[which].on_click(ctx.guard.locked(lambda w=which: look(w)))
        self.handles = LayersHandles(boxes, views)

    def apply(self, stage: str) -> None:
        """Show each node where its layer is ticked and belongs to ``stage``."""
        self.stage = stage
        for name, node in self.nodes.layer_nodes().items():
            if node is not None:
                node.visible = bool(self.handles.checkboxes[name].value) and (
                    stage in LAYERS[name].stages
                )
