"""Every estimator stage of a :class:`SceneRun` as a rerun recording; check it; serve it.

``write_recording`` logs the trace to an ``.rrd`` file with a default blueprint,
``check_recording`` validates a file, ``serve_recording`` starts the rerun web viewer
on 127.0.0.1 for it.

Frames and units: everything 3D is in the scene's world frame (a table frame, z up), mm.
Cameras follow OpenCV (x right, y down, z forward). Our pixel convention puts the centre
of the top-left pixel at (0, 0); rerun puts it at (0.5, 0.5), so every 2D position is
logged shifted by +0.5 px and the pinholes' principal points likewise (see ``_rr_px``,
``_rr_K``): an overlay sits exactly on the pixel it names.

Timelines (``sequence``; each stage resets the time afterwards, so nothing leaks):
    ``draw``        position in ``trace.draws`` (stages 1-3 of one u1 in full)
    ``triplet``     rank of a triplet by SNR (the best ``N_TRIPLETS`` = 50)
    ``hypothesis``  rank of a hypothesis by total score (0 = best; all of them)
    ``refine_iter`` refinement iterate (0 = start)

Entity paths (V views, ``v{i}`` = view i of the crop set; [static] unless a timeline
is named):
    ``world``                          ViewCoordinates RIGHT_HAND_Z_UP
    ``world/cams/v{i}``                Transform3D world_T_cam
    ``world/cams/v{i}/crop``           Pinhole (K_crop, r x r)
    ``world/cams/v{i}/crop/rgb``       Image, the crop
    ``world/cams/v{i}/crop/mask``      Image RGBA, mask probabilities coloured (over rgb)
    ``world/cams/v{i}/crop/u1_all``    Points2D, every mask sample u1 of this view
    ``world/cams/v{i}/crop/u1``        Points2D [draw]: the draw's u1 (empty in other views)
    ``world/cams/v{i}/crop/epiline``   LineStrips2D [draw]: epipolar line of u1 (or empty)
    ``world/cams/v{i}/crop/p_u2``      Points2D [draw]: p(u2 | u1) along the line, mean
                                       over the drawn c's, coloured dark -> bright (points
                                       under ``P_U2_SHOWN`` of the maximum left out)
    ``world/cams/v{i}/crop/u2``        Points2D [draw]: drawn u2s, coloured by x_err
    ``world/cams/v{i}/full``           Pinhole (K, full image size)
    ``world/cams/v{i}/full/rgb``       EncodedImage (JPEG), the full image
    ``world/cams/v{i}/full/crop_box``  Boxes2D, where the crop lies in the full image
    ``world/gt``, ``world/gt/mesh``    Transform3D world_T_obj (GT) + Mesh3D (green)
    ``world/estimate``, ``.../mesh``   Transform3D of the result + Mesh3D (orange)
    ``world/draw/surface``             Transform3D: GT pose if known, else the estimate
    ``world/draw/surface/p_c``         Points3D [draw]: surface samples (object frame)
                                       coloured by p(c | u1), log scale over 3 decades
                                       (likelier samples also drawn larger)
    ``world/draw/surface/c``           Points3D [draw]: the drawn c's
    ``world/draw/ray1``                LineStrips3D [draw]: ray of u1
    ``world/draw/ray2``                LineStrips3D [draw]: rays of the u2s, to x
    ``world/draw/x``                   Points3D [draw]: triangulated x's, coloured by x_err
    ``world/corr``                     Points3D: every valid correspondence x, by x_err
    ``world/triplet/x``                LineStrips3D [triplet]: triangle of the x's
    ``world/triplet/c_pose``           LineStrips3D [triplet]: c triangle at its own pose
    ``world/triplet/c_gt``             LineStrips3D [triplet]: c triangle at the GT pose
    ``world/triplet/pose[/mesh]``      Transform3D [triplet] + ghost Mesh3D
    ``world/hypothesis[/mesh]``        Transform3D [hypothesis] + ghost Mesh3D
    ``world/refine[/mesh]``            Transform3D [refine_iter] + ghost Mesh3D
    ``plots/draw/p_u2``                BarChart [draw]: p(u2 | u1, c0) along all lines
                                       (other views in order, concatenated)
    ``plots/triplet/snr``, ``plots/triplet/pose_err_mm``                 Scalars [triplet]
    ``plots/hypothesis/score/{total,mask,corr}``                         Scalars [hypothesis]
    ``plots/hypothesis/pose_err_mm``                                     Scalars [hypothesis]
    ``plots/refine/objective``, ``plots/refine/pose_err_mm``             Scalars [refine_iter]
    ``info/summary``                   TextDocument (markdown): command, errors, timings
    ``info/config``                    TextDocument (markdown): the estimator config
    ``info/hypothesis``                TextLog [hypothesis]: one line per hypothesis
    recording properties               ``episurf`` (command, seed, version, package
                                       versions JSON, config JSON),
                                       ``errors``, ``timings`` (numbers), ``write``
                                       (complete: bool, stages: the stages written)

x_err colours: green (0) -> yellow (``ERR_FRACTION`` = 5 % of the diameter) -> red
(twice that and more); grey where no GT is known.

The file is written under a temporary name in the target folder and renamed when done.
On Ctrl+C the partial recording is still finalised (footer written, property
``write.complete = false``), renamed to the target and the interrupt re-raised.
Content is deterministic: a fixed recording id derived from the command, seed and
config; no wall-clock columns and no start-time property. The chunk and row ids rerun
assigns still differ between writes, so the bytes differ; the decoded content does not.

Running the rerun binary (``check_recording``, ``serve_recording``) first runs
``rerun analytics disable`` once per process (the binary has no environment switch).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from core.errors import DataError
from core.trace import (
    Correspondences,
    Draw,
    Hypotheses,
    Inputs,
    Masks,
    MaskSamples,
    Refinement,
    Result,
    Triplets,
)

APP_ID = "episurf-viz"
RRD_MAGIC = b"RRF"  # the first bytes of every .rrd file ("RRF2" for this rerun)
N_TRIPLETS = 50
ERR_FRACTION = 0.05
P_U2_SHOWN = 0.01  # p_u2 overlay: points with p >= this fraction of the line maximum
_ID_NAMESPACE = uuid.UUID("5d3f6c1e-2b7a-4e0c-9a51-8c4f2e7b9d10")

GT_COLOR = (70, 200, 110)
EST_COLOR = (255, 150, 40)
GHOST_COLOR = (120, 170, 255)
REFINE_COLOR = (200, 120, 255)
U1_COLOR = (255, 60, 60)
RAY1_COLOR = (255, 90, 90)
RAY2_COLOR = (120, 140, 255)
LINE_COLOR = (0, 230, 255)
UNKNOWN_COLOR = (170, 170, 170)

# ------------------------------------------------------------------------------ helpers


def _rr_px(p: np.ndarray) -> np.ndarray:
    """Our pixel coordinates (centre of the top-left pixel at 0) -> rerun's (at 0.5)."""
    return np.asarray(p, dtype=np.float32) + np.float32(0.5)


def _rr_K(K: np.ndarray) -> np.ndarray:
    """Intrinsics in our pixel convention -> rerun's (principal point + 0.5 px)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] += 0.5 * K[2, 2]
    K[1, 2] += 0.5 * K[2, 2]
    return K


def _transform(T: np.ndarray) -> rr.Transform3D:
    """A 4x4 ``parent_T_child`` as a rerun Transform3D (parent from child)."""
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def _transform_columns(poses: np.ndarray) -> rr.ComponentColumnList:
    """(N, 4, 4) ``parent_T_child`` poses as Transform3D columns."""
    return rr.Transform3D.columns(translation=poses[:, :3, 3], mat3x3=poses[:, :3, :3])


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by a 4x4 pose."""
    return pts @ T[:3, :3].T + T[:3, 3]


def _ramp(t: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Piecewise-linear colour ramp: t in [0, 1] (N,) -> (N, 3) uint8 over ``anchors``."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64)), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(anchors))
    rgb = np.stack([np.interp(t, x, anchors[:, k]) for k in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8)


_HEAT = np.array([[20, 12, 60], [110, 30, 150], [220, 70, 80], [250, 170, 40], [255, 250, 150]])
_GOOD_BAD = np.array([[40, 200, 60], [240, 220, 40], [230, 40, 40]])


def heat_colors(t: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] -> (N, 3) uint8, dark purple (0) -> pale yellow (1)."""
    return _ramp(t, _HEAT)


def err_colors(err: np.ndarray | None, threshold: float, n: int) -> np.ndarray:
    """(n,) errors in mm -> (n, 3) uint8: green 0, yellow at ``threshold``, red >= 2x."""
    if err is None:
        return np.tile(np.array(UNKNOWN_COLOR, dtype=np.uint8), (n, 1))
    return _ramp(np.asarray(err, dtype=np.float64) / (2.0 * threshold), _GOOD_BAD)


def _softmax_rows(logp: np.ndarray) -> np.ndarray:
    """(C, L) log weights (-inf allowed) -> rows normalised to 1 (all-zero if all -inf)."""
    logp = np.asarray(logp, dtype=np.float64)
    if logp.size == 0:
        return logp
    top = np.max(logp, axis=1, keepdims=True)
    ok = np.isfinite(top)
    w = np.exp(logp - np.where(ok, top, 0.0))
    w[~np.broadcast_to(ok, w.shape)] = 0.0
    s = w.sum(axis=1, keepdims=True)
    return np.divide(w, s, out=np.zeros_like(w), where=s > 0)


def _closed(tri: np.ndarray) -> np.ndarray:
    """(3, D) triangle -> (4, D) closed strip."""
    return np.concatenate([tri, tri[:1]], axis=0)


def _empty2d() -> np.ndarray:
    return np.zeros((0, 2), dtype=np.float32)


def recording_id(sr) -> str:
    """The deterministic recording id of a SceneRun (from command, seed and config)."""
    key = json.dumps(
        {"command": sr.command, "seed": sr.config.seed, "config": sr.config.to_dict()},
        sort_keys=True,
    )
    return str(uuid.uuid5(_ID_NAMESPACE, key))


@dataclass
class _Ctx:
    """What every stage logger needs, computed once."""

    sr: object
    inputs: Inputs
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_normals: np.ndarray
    ref_pose: np.ndarray
    err_threshold: float
    radius: float
    views: list = field(default_factory=list)

    def mesh(self, color: tuple[int, ...]) -> rr.Mesh3D:
        return rr.Mesh3D(
            vertex_positions=self.mesh_vertices,
            triangle_indices=self.mesh_faces,
            vertex_normals=self.mesh_normals,
            albedo_factor=color,
        )


def _context(sr) -> _Ctx:
    inputs = sr.trace.one(Inputs)
    mesh = sr.dataset.mesh(sr.crops.obj_id)
    gt = sr.crops.world_T_obj
    ref = gt if gt is not None else sr.run.result.world_T_obj
    return _Ctx(
        sr=sr,
        inputs=inputs,
        mesh_vertices=np.asarray(mesh.vertices, dtype=np.float32),
        mesh_faces=np.asarray(mesh.faces, dtype=np.uint32),
        mesh_normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
        ref_pose=np.asarray(ref, dtype=np.float64),
        err_threshold=ERR_FRACTION * sr.diameter,
        radius=0.004 * sr.diameter,
        views=list(sr.crops.views),
    )


# ------------------------------------------------------------------------------ stages


def _log_info(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    sr = ctx.sr
    cfg = sr.config.to_dict()
    rec.send_recording_name(
        f"scene {sr.scene_id:06d} group {sr.group.group_id} obj {sr.crops.obj_id}"
    )
    rec.send_property(
        "episurf",
        rr.AnyValues(
            command=sr.command,
            seed=int(sr.config.seed),
            version=str(sr.version),
            versions=json.dumps(sr.versions, sort_keys=True),
            config=json.dumps(cfg, sort_keys=True),
        ),
    )
    summary = rr.TextDocument(_summary_markdown(sr), media_type="text/markdown")
    rec.log("info/summary", summary, static=True)
    text = "```json\n" + json.dumps(cfg, indent=2, sort_keys=True) + "\n```\n"
    rec.log("info/config", rr.TextDocument(text, media_type="text/markdown"), static=True)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def _summary_markdown(sr) -> str:
    from episurf_viz.cli import summary_lines

    res = sr.run.result
    out = [
        "# EpiSurfEmb run",
        f"**command:** `{sr.command}`  ",
        f"**seed:** {sr.config.seed}  **version:** {sr.version}  ",
        "**packages:** " + ", ".join(f"{k} {v}" for k, v in sr.versions.items()) + "  ",
        "",
        *[f"- {line}" for line in summary_lines(sr)],
        "",
    ]
    if res.errors:
        e = res.errors
        out += [
            "| error | value |",
            "|---|---|",
            f"| MSSD | {e['mssd_mm']:.3f} mm ({100 * e['mssd_mm'] / sr.diameter:.2f} % of "
            f"diameter {sr.diameter:.1f} mm) |",
            f"| MSPD | {e['mspd_px']:.3f} px |",
            f"| rotation | {e['rot_deg']:.3f} deg |",
            f"| translation | {e['trans_mm']:.3f} mm |",
            "",
        ]
    out += [
        "## Timelines",
        "- `draw`: one u1 per step: u1, epipolar lines, p(u2|u1), u2s, rays, x's; "
        "p(c|u1) on the surface at the GT pose",
        f"- `triplet`: the best {N_TRIPLETS} triplets by SNR (triangles of x and c)",
        "- `hypothesis`: all hypotheses ranked by total score (0 = best), ghost mesh",
        "- `refine_iter`: the refinement trajectory",
        "",
        "Green mesh: GT pose; orange mesh: estimate. x colours: green good -> red bad "
        f"({100 * ERR_FRACTION:.0f} % of the diameter = yellow).",
    ]
    return "\n".join(out)


def _log_cameras(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    sr = ctx.sr
    scene = sr.dataset.scene(sr.scene_id)
    for i, v in enumerate(ctx.views):
        base = f"world/cams/v{i}"
        dist = float(np.linalg.norm(v.world_T_cam[:3, 3] - ctx.ref_pose[:3, 3]))
        rec.log(base, _transform(v.world_T_cam), static=True)
        r = v.res
        rec.log(
            f"{base}/crop",
            rr.Pinhole(
                image_from_camera=_rr_K(v.K_crop),
                resolution=[r, r],
                image_plane_distance=0.3 * dist,
                color=(255, 255, 255),
            ),
            static=True,
        )
        rec.log(f"{base}/crop/rgb", rr.Image(v.rgb, draw_order=0.0), static=True)
        w, h = v.image_size
        rec.log(
            f"{base}/full",
            rr.Pinhole(
                image_from_camera=_rr_K(v.K), resolution=[w, h], image_plane_distance=0.1 * dist
            ),
            static=True,
        )
        full = rr.Image(scene.rgb(v.im_id)).compress(jpeg_quality=90)
        rec.log(f"{base}/full/rgb", full, static=True)
        x0, y0, side = v.box
        rec.log(
            f"{base}/full/crop_box",
            rr.Boxes2D(mins=[[x0, y0]], sizes=[[side, side]], colors=[LINE_COLOR]),
            static=True,
        )


def _log_masks(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    masks = ctx.sr.trace.get(Masks)
    samples = ctx.sr.trace.get(MaskSamples)
    for i in range(len(ctx.views)):
        base = f"world/cams/v{i}/crop"
        if masks is not None:
            p = np.clip(np.asarray(masks.probs[i], dtype=np.float64), 0.0, 1.0)
            rgba = np.concatenate(
                [
                    heat_colors(p.ravel()).reshape(*p.shape, 3),
                    (p * 80).astype(np.uint8)[..., None],
                ],
                axis=-1,
            )
            rec.log(f"{base}/mask", rr.Image(rgba, draw_order=1.0), static=True)
        if samples is not None:
            pix = samples.pix[samples.view == i]
            rec.log(
                f"{base}/u1_all",
                rr.Points2D(_rr_px(pix), radii=0.5, colors=(255, 255, 255), draw_order=10.0),
                static=True,
            )


def _log_objects(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    gt = ctx.sr.crops.world_T_obj
    if gt is not None:
        rec.log("world/gt", _transform(gt), static=True)
        rec.log("world/gt/mesh", ctx.mesh(GT_COLOR), static=True)
    rec.log("world/estimate", _transform(ctx.sr.run.result.world_T_obj), static=True)
    rec.log("world/estimate/mesh", ctx.mesh(EST_COLOR), static=True)


def _log_draws(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    draws = ctx.sr.trace.draws
    rec.log("world/draw/surface", _transform(ctx.ref_pose), static=True)
    for i, d in enumerate(draws):
        rec.set_time("draw", sequence=i)
        if i == 0:
            rec.log(
                "world/draw/surface/p_c",
                rr.Points3D(ctx.inputs.surface_points, radii=ctx.radius),
            )
        _log_draw_2d(rec, ctx, d)
        _log_draw_3d(rec, ctx, d)
    rec.reset_time()


def _log_draw_2d(rec: rr.RecordingStream, ctx: _Ctx, d: Draw) -> None:
    lines = {ln.view: ln for ln in d.lines}
    probs = _u2_probabilities(d)
    ok_u2 = (d.u2_view >= 0) & np.all(np.isfinite(d.u2_pix), axis=-1)
    u2_col = err_colors(d.x_err, ctx.err_threshold, d.u2_view.size).reshape(*d.u2_view.shape, 3)
    for v in range(len(ctx.views)):
        base = f"world/cams/v{v}/crop"
        if v == d.view:
            u1 = rr.Points2D(
                _rr_px(d.pix[None]),
                radii=3.0,
                colors=[U1_COLOR],
                labels=[f"u1 (draw {d.index})"],
                draw_order=30.0,
            )
        else:
            u1 = rr.Points2D(_empty2d())
        rec.log(f"{base}/u1", u1)
        ln = lines.get(v)
        seg = ln.segment if ln is not None else None
        if seg is not None and np.all(np.isfinite(seg)):
            rec.log(
                f"{base}/epiline",
                rr.LineStrips2D([_rr_px(seg)], colors=[LINE_COLOR], radii=0.5, draw_order=15.0),
            )
        else:
            rec.log(f"{base}/epiline", rr.LineStrips2D([]))
        if ln is not None and len(ln.pix):
            p = probs[v]
            t = p / max(float(p.max()), 1e-30)
            keep = t >= P_U2_SHOWN
            t = t[keep]
            rec.log(
                f"{base}/p_u2",
                rr.Points2D(
                    _rr_px(ln.pix[keep]), radii=1.2, colors=heat_colors(t), draw_order=20.0
                ),
            )
        else:
            rec.log(f"{base}/p_u2", rr.Points2D(_empty2d()))
        sel = ok_u2 & (d.u2_view == v)
        ci, ki = np.nonzero(sel)
        rec.log(
            f"{base}/u2",
            rr.Points2D(
                _rr_px(d.u2_pix[sel].reshape(-1, 2)),
                radii=2.0,
                colors=u2_col[sel].reshape(-1, 3),
                labels=[f"c{c} u2 {k}" for c, k in zip(ci, ki, strict=True)],
                show_labels=False,
                draw_order=25.0,
            ),
        )
    first_c = _first_c_along_lines(d)
    rec.log("plots/draw/p_u2", rr.BarChart(first_c, color=LINE_COLOR))


def _u2_probabilities(d: Draw) -> dict[int, np.ndarray]:
    """Per other view, p(u2 | u1) along its line: softmax over all lines, mean over c."""
    if not d.lines:
        return {}
    logp = np.concatenate([ln.log_p_u2 for ln in d.lines], axis=1)
    mix = _softmax_rows(logp).mean(axis=0) if logp.shape[0] else np.zeros(logp.shape[1])
    out, start = {}, 0
    for ln in d.lines:
        n = ln.log_p_u2.shape[1]
        out[ln.view] = mix[start : start + n]
        start += n
    return out


def _first_c_along_lines(d: Draw) -> np.ndarray:
    """p(u2 | u1, c0) over all lines concatenated (views in order), (sum L,)."""
    if not d.lines or d.lines[0].log_p_u2.shape[0] == 0:
        return np.zeros(1)
    logp = np.concatenate([ln.log_p_u2[:1] for ln in d.lines], axis=1)
    return _softmax_rows(logp)[0]


def _log_draw_3d(rec: rr.RecordingStream, ctx: _Ctx, d: Draw) -> None:
    p = np.asarray(d.p_c, dtype=np.float64)
    pmax = max(float(p.max()), 1e-30) if p.size else 1.0
    t = 1.0 + np.log10(np.maximum(p / pmax, 1e-12)) / 3.0
    t = np.clip(t, 0.0, 1.0)
    radii = (ctx.radius * (0.7 + 2.3 * t**2)).astype(np.float32)  # peaks stand out
    rec.log("world/draw/surface/p_c", rr.Points3D.from_fields(colors=heat_colors(t), radii=radii))
    c_labels = [
        f"c{k}" + (f" err {d.c_err[k]:.1f} mm" if d.c_err is not None else "")
        for k in range(len(d.c))
    ]
    rec.log(
        "world/draw/surface/c",
        rr.Points3D(
            d.c,
            radii=5.0 * ctx.radius,
            colors=err_colors(d.c_err, ctx.err_threshold, len(d.c)),
            labels=c_labels,
            show_labels=False,
        ),
    )
    x = d.x.reshape(-1, 3)
    ok = np.all(np.isfinite(x), axis=1) & (d.u2_view.reshape(-1) >= 0)
    x_err = None if d.x_err is None else d.x_err.reshape(-1)[ok]
    rec.log(
        "world/draw/x",
        rr.Points3D(
            x[ok], radii=2.0 * ctx.radius, colors=err_colors(x_err, ctx.err_threshold, ok.sum())
        ),
    )
    o1, d1 = d.ray1_origin, d.ray1_dir / np.linalg.norm(d.ray1_dir)
    reach = (x[ok] - o1) @ d1
    t1 = (
        1.05 * float(reach.max()) if reach.size else float(np.linalg.norm(ctx.ref_pose[:3, 3] - o1))
    )
    rec.log(
        "world/draw/ray1",
        rr.LineStrips3D(
            [np.stack([o1, o1 + t1 * d1])], colors=[RAY1_COLOR], radii=0.5 * ctx.radius
        ),
    )
    o2 = d.ray2_origin.reshape(-1, 3)[ok]
    d2 = d.ray2_dir.reshape(-1, 3)[ok]
    d2 = d2 / np.linalg.norm(d2, axis=1, keepdims=True)
    t2 = np.einsum("ij,ij->i", x[ok] - o2, d2)[:, None]
    strips = np.stack([o2, o2 + 1.05 * t2 * d2], axis=1)
    rec.log(
        "world/draw/ray2",
        rr.LineStrips3D(list(strips), colors=[RAY2_COLOR], radii=0.3 * ctx.radius),
    )


def _log_correspondences(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    corr = ctx.sr.trace.get(Correspondences)
    if corr is None:
        return
    ok = corr.valid & np.all(np.isfinite(corr.x), axis=1)
    err = None if corr.x_err is None else corr.x_err[ok]
    rec.log(
        "world/corr",
        rr.Points3D(
            corr.x[ok], radii=0.4 * ctx.radius, colors=err_colors(err, ctx.err_threshold, ok.sum())
        ),
        static=True,
    )


def _log_triplets(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    tr = ctx.sr.trace.get(Triplets)
    corr = ctx.sr.trace.get(Correspondences)
    if tr is None or corr is None or len(tr.snr) == 0:
        return
    n = min(N_TRIPLETS, len(tr.snr))
    gt = ctx.sr.crops.world_T_obj
    r = 0.4 * ctx.radius
    for t in range(n):
        rec.set_time("triplet", sequence=t)
        ix = tr.idx[t]
        X, C = corr.x[ix], corr.c[ix]
        rec.log("world/triplet/x", rr.LineStrips3D([_closed(X)], colors=[LINE_COLOR], radii=r))
        c_pose = _closed(_apply(tr.poses[t], C))
        rec.log("world/triplet/c_pose", rr.LineStrips3D([c_pose], colors=[GHOST_COLOR], radii=r))
        if gt is not None:
            c_gt = _closed(_apply(gt, C))
            rec.log("world/triplet/c_gt", rr.LineStrips3D([c_gt], colors=[GT_COLOR], radii=r))
        if t == 0:
            rec.log("world/triplet/pose/mesh", ctx.mesh((*GHOST_COLOR, 120)))
    rec.reset_time()
    steps = [rr.TimeColumn("triplet", sequence=np.arange(n))]
    rec.send_columns("world/triplet/pose", indexes=steps, columns=_transform_columns(tr.poses[:n]))
    _scalar_series(rec, "plots/triplet/snr", "SNR", steps, tr.snr[:n], (255, 200, 60))
    if tr.pose_err is not None:
        _scalar_series(
            rec, "plots/triplet/pose_err_mm", "pose error (mm)", steps, tr.pose_err[:n], U1_COLOR
        )


def _scalar_series(
    rec: rr.RecordingStream,
    path: str,
    name: str,
    indexes: list,
    values: np.ndarray,
    color: tuple[int, int, int],
) -> None:
    rec.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)
    vals = np.asarray(values, dtype=np.float64)
    rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=vals))


def hypothesis_order(hyp: Hypotheses) -> np.ndarray:
    """Hypothesis indices by total score, best first (stable for ties)."""
    return np.argsort(-np.asarray(hyp.total, dtype=np.float64), kind="stable")


def _log_hypotheses(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    hyp = ctx.sr.trace.get(Hypotheses)
    if hyp is None or len(hyp.total) == 0:
        return
    order = hypothesis_order(hyp)
    n = len(order)
    steps = [rr.TimeColumn("hypothesis", sequence=np.arange(n))]
    rec.set_time("hypothesis", sequence=0)
    rec.log("world/hypothesis/mesh", ctx.mesh((*GHOST_COLOR, 140)))
    rec.reset_time()
    rec.send_columns(
        "world/hypothesis", indexes=steps, columns=_transform_columns(hyp.poses[order])
    )
    score = "plots/hypothesis/score"
    _scalar_series(rec, f"{score}/total", "total", steps, hyp.total[order], (255, 255, 255))
    _scalar_series(rec, f"{score}/mask", "mask", steps, hyp.mask_score[order], (90, 200, 255))
    _scalar_series(rec, f"{score}/corr", "corr", steps, hyp.corr_score[order], (255, 150, 40))
    if hyp.pose_err is not None:
        _scalar_series(
            rec,
            "plots/hypothesis/pose_err_mm",
            "pose error (mm)",
            steps,
            hyp.pose_err[order],
            U1_COLOR,
        )
    texts = []
    for rank, h in enumerate(order):
        line = (
            f"rank {rank}: hypothesis {h}{' (winner)' if h == hyp.best else ''}  total "
            f"{hyp.total[h]:.4f}  mask {hyp.mask_score[h]:.4f}  corr {hyp.corr_score[h]:.4f}"
        )
        if hyp.pose_err is not None:
            line += f"  pose err {hyp.pose_err[h]:.2f} mm"
        texts.append(line)
    rec.send_columns("info/hypothesis", indexes=steps, columns=rr.TextLog.columns(text=texts))


def _log_refinement(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    ref = ctx.sr.trace.get(Refinement)
    if ref is None or len(ref.poses) == 0:
        return
    n = len(ref.poses)
    steps = [rr.TimeColumn("refine_iter", sequence=np.arange(n))]
    rec.set_time("refine_iter", sequence=0)
    rec.log("world/refine/mesh", ctx.mesh((*REFINE_COLOR, 160)))
    rec.reset_time()
    rec.send_columns("world/refine", indexes=steps, columns=_transform_columns(ref.poses))
    _scalar_series(rec, "plots/refine/objective", "objective", steps, ref.objective, REFINE_COLOR)
    if ref.pose_err is not None:
        _scalar_series(
            rec, "plots/refine/pose_err_mm", "pose error (mm)", steps, ref.pose_err, U1_COLOR
        )


def _log_result(rec: rr.RecordingStream, ctx: _Ctx) -> None:
    res = ctx.sr.trace.get(Result) or ctx.sr.run.result
    rec.send_property(
        "timings", rr.AnyValues(**{k: float(v) for k, v in sorted(res.timings.items())})
    )
    if res.errors:
        errs = {k: float(v) for k, v in sorted(res.errors.items())}
        errs["mssd_pct_diameter"] = 100.0 * errs["mssd_mm"] / ctx.sr.diameter
        rec.send_property("errors", rr.AnyValues(**errs))


STAGES: tuple[Callable[[rr.RecordingStream, _Ctx], None], ...] = (
    _log_info,
    _log_cameras,
    _log_masks,
    _log_objects,
    _log_draws,
    _log_correspondences,
    _log_triplets,
    _log_hypotheses,
    _log_refinement,
    _log_result,
)

# ------------------------------------------------------------------------------ blueprint


def _oblique(away: np.ndarray) -> np.ndarray:
    """Unit direction 40 degrees above the table, on the side of ``away`` (world z up)."""
    flat = np.array([away[0], away[1], 0.0])
    if np.linalg.norm(flat) < 1e-6:
        flat = np.array([1.0, 0.0, 0.0])
    flat /= np.linalg.norm(flat)
    el = np.deg2rad(40.0)
    return np.cos(el) * flat + np.array([0.0, 0.0, np.sin(el)])


def build_blueprint(sr) -> rrb.Blueprint:
    """The default layout: big 3D world view, plots and text on the right, crops below."""
    n = len(sr.crops)
    ref = sr.crops.world_T_obj if sr.crops.world_T_obj is not None else sr.run.result.world_T_obj
    target = np.asarray(ref, dtype=np.float64)[:3, 3]
    cams = np.stack([v.world_T_cam[:3, 3] for v in sr.crops.views])
    eye = target + 2.5 * sr.diameter * _oblique(cams.mean(axis=0) - target)
    hidden = [f"- world/cams/v{i}/full/**" for i in range(n)]
    world = rrb.Spatial3DView(
        origin="world",
        name="world (mm)",
        contents=["+ $origin/**", *hidden],
        eye_controls=rrb.EyeControls3D(position=eye, look_target=target, eye_up=[0, 0, 1]),
    )
    surface = rrb.Spatial3DView(
        origin="world/draw/surface", name="p(c|u1) on the surface (object frame)"
    )
    plots = rrb.Tabs(
        surface,
        rrb.BarChartView(origin="plots/draw/p_u2", name="p(u2|u1,c0)"),
        rrb.TimeSeriesView(origin="plots/triplet/snr", name="triplet SNR"),
        rrb.TimeSeriesView(origin="plots/triplet/pose_err_mm", name="triplet error"),
        rrb.TimeSeriesView(origin="plots/hypothesis/score", name="hypothesis scores"),
        rrb.TimeSeriesView(origin="plots/hypothesis/pose_err_mm", name="hypothesis error"),
        rrb.TextLogView(origin="info/hypothesis", name="hypotheses"),
        rrb.TimeSeriesView(origin="plots/refine/objective", name="refine objective"),
        rrb.TimeSeriesView(origin="plots/refine/pose_err_mm", name="refine error"),
    )
    side = rrb.Vertical(
        rrb.Tabs(
            rrb.TextDocumentView(origin="info/summary", name="summary"),
            rrb.TextDocumentView(origin="info/config", name="config"),
        ),
        plots,
        row_shares=[1, 1],
    )
    crops = rrb.Horizontal(
        *[rrb.Spatial2DView(origin=f"world/cams/v{i}/crop", name=f"crop v{i}") for i in range(n)],
        name="crops",
    )
    fulls = rrb.Horizontal(
        *[rrb.Spatial2DView(origin=f"world/cams/v{i}/full", name=f"image v{i}") for i in range(n)],
        name="full images",
    )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(world, side, column_shares=[2, 1]),
            rrb.Tabs(crops, fulls),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="draw", state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )


# ------------------------------------------------------------------------------ writing


def _open_stream(sr) -> rr.RecordingStream:
    batcher = rr.ChunkBatcherConfig(
        flush_tick=timedelta(days=1), flush_num_bytes=8 << 20, flush_num_rows=4096
    )
    rec = rr.RecordingStream(
        APP_ID, recording_id=recording_id(sr), send_properties=False, batcher_config=batcher
    )
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore Ctrl+C and SIGTERM while finalising a file (main thread only; elsewhere a
    no-op): a second signal must not cut the footer or the rename short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def write_recording(sr, path: Path, force: bool = False) -> None:
    """Log every stage of ``sr.trace`` to a rerun recording at ``path`` (``.rrd``).

    Refuses to overwrite an existing file unless ``force`` (DataError). Writes to a
    temporary file in the same folder and renames it at the end; on Ctrl+C the partial
    recording is finalised and renamed all the same, then the interrupt is re-raised.
    """
    path = Path(path)
    if path.suffix != ".rrd":
        raise DataError(f"{path}: a rerun recording must end in .rrd")
    if path.is_dir():
        raise DataError(f"{path} is a folder; expected a .rrd file name")
    if path.exists() and not force:
        raise DataError(f"{path} exists; pass --force to overwrite it")
    if not path.parent.is_dir():
        raise DataError(f"{path}: folder {path.parent} does not exist")
    ctx = _context(sr)
    try:
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=".partial.rrd", dir=path.parent
        )
    except OSError as e:
        raise DataError(f"{path}: cannot write in folder {path.parent} ({e.strerror})") from None
    os.close(fd)
    tmp = Path(tmp_name)
    rec = _open_stream(sr)
    written: list[str] = []
    done = interrupted = False
    try:
        rec.save(tmp, default_blueprint=build_blueprint(sr))
        for stage in STAGES:
            stage(rec, ctx)
            written.append(stage.__name__.removeprefix("_log_"))
        done = True
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        with _sigint_ignored():
            _finish(rec, tmp, path, keep=done or interrupted, complete=done, written=written)


def _finish(
    rec: rr.RecordingStream, tmp: Path, path: Path, keep: bool, complete: bool, written: list
) -> None:
    """Flush and close the stream (footer), then rename or remove the temporary file."""
    try:
        if keep:
            rec.reset_time()
            status = rr.AnyValues(complete=complete, stages=",".join(written))
            rec.send_property("write", status)
        rec.flush()
    finally:
        rec.disconnect()
        if keep:
            os.replace(tmp, path)
        else:
            tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------------------ checking


def rerun_binary() -> Path:
    """The real rerun CLI/viewer binary shipped in the rerun-sdk wheel (not the wrapper)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / "rerun"
    if not exe.is_file():
        raise DataError(f"{exe}: the rerun binary is missing; reinstall rerun-sdk")
    return exe


_analytics_done = False


def _disable_analytics() -> None:
    """Run ``rerun analytics disable`` once per process (it has no environment switch)."""
    global _analytics_done
    if _analytics_done:
        return
    _analytics_done = True
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        subprocess.run(
            [str(rerun_binary()), "analytics", "disable"], capture_output=True, timeout=30
        )


def _verify_reason(output: str) -> str:
    """The most telling line of ``rerun rrd verify`` output."""
    plain = re.sub(r"\x1b\[[0-9;]*m", "", output)
    lines = [ln.strip() for ln in plain.splitlines() if ln.strip()]
    lines = [ln for ln in lines if " ERROR " not in ln and " WARN " not in ln]
    useful = [ln for ln in lines if "Verification failed" not in ln]
    pick = (useful or lines or ["unknown error"])[-1]
    pick = pick.removeprefix("Error: ")
    return pick if len(pick) <= 200 else pick[:197] + "..."


def check_recording(path: Path) -> None:
    """Raise DataError (one line) unless ``path`` is a complete, valid rerun recording."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if not path.is_file():
        raise DataError(f"{path}: not a file")
    if path.suffix != ".rrd":
        raise DataError(f"{path}: not a rerun recording (expected a .rrd file)")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise DataError(f"{path}: cannot read the file ({e.strerror})") from None
    if not head:
        raise DataError(f"{path}: not a valid rerun recording (the file is empty)")
    if not head.startswith(RRD_MAGIC):
        raise DataError(f"{path}: not a valid rerun recording (no rerun file header)")
    _disable_analytics()
    try:
        out = subprocess.run(
            [str(rerun_binary()), "rrd", "verify", str(path)],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "RUST_LOG": "off"},
        )
    except subprocess.TimeoutExpired as e:
        raise DataError(f"{path}: 'rerun rrd verify' did not finish in {e.timeout} s") from None
    if out.returncode != 0:
        reason = _verify_reason(out.stdout + "\n" + out.stderr)
        raise DataError(f"{path}: not a valid rerun recording ({reason})")
    # `rrd verify` accepts a file with no recording in it (empty, a header only, cut right
    # after the header) and says "0 files verified"
    if not re.search(r"\b1 file verified", out.stdout + out.stderr):
        raise DataError(f"{path}: not a valid rerun recording (it holds no recording data)")


# ------------------------------------------------------------------------------ serving


def port_free(port: int) -> bool:
    """Whether ``port`` can be bound on 127.0.0.1 now."""
    return _port_free(port)


def free_port() -> int:
    """A port that is free on 127.0.0.1 now (asked of the OS)."""
    return _free_port()


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


class RerunServer:
    """A running ``rerun FILE --serve-web`` child (its own process group).

    Attributes:
        url: the web viewer page with the recording loaded (http, 127.0.0.1).
        grpc_url: the gRPC proxy the page reads the recording from.
        web_port, grpc_port: the two ports; ``pid``: the child (= its process group id).
    """

    def __init__(self, path: Path, web_port: int, grpc_port: int, log_path: Path):
        self.path = path
        self.web_port = web_port
        self.grpc_port = grpc_port
        self.log_path = log_path
        self.grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.url = f"http://127.0.0.1:{web_port}/?url={quote(self.grpc_url, safe='')}"
        self._log = open(log_path, "wb")  # noqa: SIM115 (closed in stop)
        cmd = [
            str(rerun_binary()),
            str(path),
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(web_port),
        ]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.pid = self.proc.pid
        self._stopped = False
        atexit.register(self.stop)

    def _wait_ready(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                tail = self.log_tail()
                self.stop()
                raise DataError(
                    f"rerun web viewer for {self.path} exited with code {self.proc.returncode}"
                    f": {tail}"
                )
            if _listening(self.web_port) and _listening(self.grpc_port):
                return
            time.sleep(0.1)
        self.stop()
        raise DataError(f"rerun web viewer for {self.path} did not start within {timeout:.0f} s")

    def log_tail(self, n: int = 400) -> str:
        """The end of the child's output (one line)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " ".join(text.split())[-n:]

    def wait(self) -> int:
        """Block until the child exits (or Ctrl+C, which propagates); its exit code."""
        return self.proc.wait()

    def stop(self) -> None:
        """Terminate the child's whole process group (idempotent); no orphans."""
        if self._stopped:
            return
        self._stopped = True
        for sig, grace in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, sig)
            try:
                self.proc.wait(timeout=grace)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGKILL)  # stragglers of the group, if any
        self._log.close()
        with contextlib.suppress(OSError):
            self.log_path.unlink()
        atexit.unregister(self.stop)

    def __enter__(self) -> RerunServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_recording(path: Path, port: int = 9090, timeout: float = 30.0) -> RerunServer:
    """Serve a recording in the rerun web viewer on 127.0.0.1.

    Args:
        path: the ``.rrd`` file.
        port: the web page's port (0 = any free port); the gRPC port is any free port.
        timeout: seconds to wait for both ports to listen.

    Returns:
        a :class:`RerunServer` with ``.url``, ``.wait()`` and ``.stop()``.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    if not 0 <= int(port) <= 65535:
        raise DataError(f"port {port}: expected 0 to 65535 (0: any free port)")
    if port and not _port_free(port):
        raise DataError(f"port {port} on 127.0.0.1 is in use; pick another with --port")
    web_port = port or _free_port()
    grpc_port = _free_port()
    while grpc_port == web_port:
        grpc_port = _free_port()
    _disable_analytics()
    fd, log_name = tempfile.mkstemp(prefix="episurf-rerun-", suffix=".log")
    os.close(fd)
    server = RerunServer(path.resolve(), web_port, grpc_port, Path(log_name))
    server._wait_ready(timeout)
    return server
