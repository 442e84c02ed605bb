"""viser: the static scene (grid, frustums with their crops, meshes, the x cloud), the
masks stage's u1 samples, the Layers panel and the browser camera views."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser

from episurf_viz.view import style

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


def build_nodes(dbg: ViserDebugger) -> None:
    from episurf_viz.viser.app import STAGES, pose_kw

    sc, h, vs = dbg.server.scene, dbg.handles, dbg.vm.scene
    sc.set_up_direction("+z")
    cams = np.array([c.world_T_cam[:3, 3] for c in vs.cameras])
    dist = float(np.linalg.norm(cams - vs.centre, axis=1).max())
    pos, at = camera_view(dbg, "planes")
    ic = dbg.server.initial_camera
    ic.position = tuple(pos)
    ic.look_at = tuple(at)
    ic.up = (0.0, 0.0, 1.0)
    ic.near = max(1.0, 0.01 * vs.diameter)
    ic.far = 100.0 * dist
    extent = float(np.ceil(2.4 * dist / 100.0) * 100.0)
    h["grid"] = sc.add_grid(
        "/grid",
        width=extent,
        height=extent,
        plane="xy",
        cell_size=50.0,
        section_size=250.0,
        fade_distance=6.0 * dist,
    )
    h["world"] = sc.add_frame(
        "/world", axes_length=0.6 * vs.diameter, axes_radius=0.012 * vs.diameter
    )
    for g, img, cam in zip(dbg.geoms, dbg.rgb_images, vs.cameras, strict=True):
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
        fr.on_click(dbg.frustum_click_cb(g.index))
        h[f"frustum_{g.index}"] = fr
        h[f"label_{g.index}"] = sc.add_label(
            f"/cams/{g.index}/label", f"view {g.index} (im {cam.im_id})", font_screen_scale=0.8
        )
    mesh_kw = dict(vertices=vs.verts, faces=vs.faces, flat_shading=False)
    if vs.gt_pose is not None:
        h["gt_mesh"] = sc.add_mesh_simple(
            "/gt_mesh", color=style.GT_COLOR, opacity=0.45, **mesh_kw, **pose_kw(vs.gt_pose)
        )
    h["est_mesh"] = sc.add_mesh_simple(
        "/est_mesh", color=style.EST_COLOR, opacity=0.9, **mesh_kw, **pose_kw(vs.est_pose)
    )
    if vs.n_u1:
        h["cloud"] = sc.add_point_cloud(
            "/cloud",
            points=vs.cloud,
            colors=vs.cloud_colors,
            point_size=vs.diameter / 220.0,
            point_shape="circle",
            precision="float32",
        )
    for st in STAGES[:4]:
        h[f"stage_{st}"] = sc.add_frame(f"/stage_{st}", show_axes=False, visible=False)
    if vs.n_u1:
        pts = np.concatenate(
            [g.plane_points(c.u1_pix) for g, c in zip(dbg.geoms, vs.cameras, strict=True)]
        )
        h["u1_samples"] = sc.add_point_cloud(
            "/stage_masks/u1",
            points=pts.astype(np.float32),
            colors=style.U1_SAMPLES_COLOR,
            point_size=2.0 * dbg.pt_mark,
            point_shape="circle",
            precision="float32",
        )


def build_layers_gui(dbg: ViserDebugger) -> None:
    from episurf_viz.viser.app import LAYERS

    gui, g = dbg.server.gui, dbg.gui
    with gui.add_folder("Layers", expand_by_default=False):
        for node, (label, _stages) in LAYERS.items():
            key = f"show_{node}"
            g[key] = gui.add_checkbox(label, True, disabled=node not in dbg.handles)
            g[key].on_update(dbg.locked(dbg.apply_layers))
        for which, label, icon in (
            ("object", "View: the object", viser.Icon.FOCUS_2),
            ("planes", "View: object and images", viser.Icon.PHOTO),
            ("all", "View: all cameras", viser.Icon.CAMERA),
        ):
            g[f"view_{which}"] = gui.add_button(label, icon=icon)
            g[f"view_{which}"].on_click(dbg.locked(lambda w=which: dbg.look(w)))


def camera_view(dbg: ViserDebugger, which: str = "planes") -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a browser camera view, from the cameras' mean direction.

    ``which``: "object" (close to the object), "planes" (the object and the frustums'
    image planes; the initial view) or "all" (every camera).
    """
    vs = dbg.vm.scene
    cams = np.array([c.world_T_cam[:3, 3] for c in vs.cameras])
    away = cams.mean(axis=0) - vs.centre
    away /= max(np.linalg.norm(away), 1e-9)
    dist = float(np.linalg.norm(cams - vs.centre, axis=1).max())
    d = {
        "object": 3.0 * vs.diameter,
        "planes": max(4.0 * vs.diameter, 0.6 * (1 - dbg.image_plane) * dist),
        "all": 1.3 * dist,
    }[which]
    return vs.centre + away * d, vs.centre.copy()
