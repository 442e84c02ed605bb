"""rerun: the cameras with their crops and full images, the masks, the meshes, the x cloud."""

from __future__ import annotations

import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import mesh, radius, rr_K, rr_px, transform
from episurf_viz.view import RunView, style


def log_cameras(rec: rr.RecordingStream, vm: RunView) -> None:
    scene = vm.sr.dataset.scene(vm.sr.scene_id)
    for cam in vm.scene.cameras:
        paths = entities.view(cam.index)
        rec.log(paths.cam, transform(cam.world_T_cam), static=True)
        r = cam.res
        rec.log(
            paths.crop,
            rr.Pinhole(
                image_from_camera=rr_K(cam.K_crop),
                resolution=[r, r],
                image_plane_distance=0.3 * cam.distance,
                color=(255, 255, 255),
            ),
            static=True,
        )
        rec.log(paths.crop_rgb, rr.Image(cam.rgb, draw_order=0.0), static=True)
        w, h = cam.image_size
        rec.log(
            paths.full,
            rr.Pinhole(
                image_from_camera=rr_K(cam.K),
                resolution=[w, h],
                image_plane_distance=0.1 * cam.distance,
            ),
            static=True,
        )
        full = rr.Image(scene.rgb(cam.im_id)).compress(jpeg_quality=90)
        rec.log(paths.full_rgb, full, static=True)
        x0, y0, side = cam.box
        rec.log(
            paths.crop_box,
            rr.Boxes2D(mins=[[x0, y0]], sizes=[[side, side]], colors=[style.LINE_COLOR]),
            static=True,
        )


def log_masks(rec: rr.RecordingStream, vm: RunView) -> None:
    for cam in vm.scene.cameras:
        paths = entities.view(cam.index)
        if cam.mask_prob is not None:
            rgba = style.mask_rgba(cam.mask_prob)
            rec.log(paths.crop_mask, rr.Image(rgba, draw_order=1.0), static=True)
        if vm.scene.n_u1:
            rec.log(
                paths.u1_all,
                rr.Points2D(
                    rr_px(cam.u1_pix), radii=0.5, colors=style.U1_SAMPLES_COLOR, draw_order=10.0
                ),
                static=True,
            )


def log_objects(rec: rr.RecordingStream, vm: RunView) -> None:
    sc = vm.scene
    if sc.gt_pose is not None:
        rec.log(entities.GT, transform(sc.gt_pose), static=True)
        rec.log(entities.GT_MESH, mesh(sc, style.GT_COLOR), static=True)
    rec.log(entities.ESTIMATE, transform(sc.est_pose), static=True)
    rec.log(entities.ESTIMATE_MESH, mesh(sc, style.EST_COLOR), static=True)


def log_correspondences(rec: rr.RecordingStream, vm: RunView) -> None:
    sc = vm.scene
    if not sc.n_u1:
        return
    rec.log(
        entities.CORR,
        rr.Points3D(sc.cloud, radii=0.4 * radius(sc), colors=sc.cloud_colors),
        static=True,
    )
