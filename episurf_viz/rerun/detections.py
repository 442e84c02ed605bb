"""rerun: the Detections stage of a linked-set run (:mod:`episurf_viz.view.detections`):
each group image as a pinhole with its detection boxes (coloured by status, labelled
``obj O 0.93``) and the set's projected boxes, each member's single-view estimate as a
ghost mesh, the set's links as lines between those estimates, and the unlinked detections'
reasons as a text document."""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import mesh, rr_K, transform
from episurf_viz.view import RunView, style
from episurf_viz.view.detections import unlinked_markdown


def log_detections(rec: rr.RecordingStream, vm: RunView) -> None:
    dv = vm.detections
    if dv is None:
        return
    dist = float(np.median([np.linalg.norm(g.world_T_cam[:3, 3]) for g in dv.images]))
    for k, img in enumerate(dv.images):
        paths = entities.detection_image(k)
        rec.log(paths.cam, transform(img.world_T_cam), static=True)
        h, w = img.rgb.shape[:2]
        pinhole = rr.Pinhole(
            image_from_camera=rr_K(img.K), resolution=[w, h], image_plane_distance=0.1 * dist
        )
        rec.log(paths.image, pinhole, static=True)
        rec.log(paths.rgb, rr.Image(img.rgb).compress(jpeg_quality=90), static=True)
        mine = [b for b in dv.boxes if b.im_id == img.im_id]
        if mine:
            rec.log(
                paths.boxes,
                rr.Boxes2D(
                    array=np.stack([b.box for b in mine]),
                    array_format=rr.Box2DFormat.XYXY,
                    colors=[b.color for b in mine],
                    labels=[b.label for b in mine],
                ),
                static=True,
            )
        if img.im_id in dv.projected:
            rec.log(
                paths.projected,
                rr.Boxes2D(
                    array=dv.projected[img.im_id][None],
                    array_format=rr.Box2DFormat.XYXY,
                    colors=[style.DET_PROJECTED_COLOR],
                    labels=[f"set {dv.chosen} projected"],
                ),
                static=True,
            )
    for pos, T in dv.ghosts.items():
        rec.log(entities.detection_ghost(pos), transform(T), static=True)
        ghost = mesh(vm.scene, (*style.DET_GHOST_COLOR, 128))
        rec.log(entities.mesh_of(entities.detection_ghost(pos)), ghost, static=True)
    if len(dv.links):
        centre = {p: T[:3, 3] for p, T in dv.ghosts.items()}
        strips = [np.stack([centre[int(a)], centre[int(b)]]) for a, b in dv.links]
        rec.log(
            entities.DETECTION_LINKS,
            rr.LineStrips3D(strips, colors=style.DET_LINK_COLOR),
            static=True,
        )
    rec.log(
        entities.INFO_DETECTIONS,
        rr.TextDocument(unlinked_markdown(dv), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
