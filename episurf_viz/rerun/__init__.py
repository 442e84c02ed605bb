"""The rerun recording: a thin renderer of the view model (:mod:`episurf_viz.view`).

``write_recording`` logs the view model of a scene run to an ``.rrd`` file with a default
blueprint (:mod:`.recording`, where ``LiveRecording`` writes and streams the same while the
run is estimated, stage by stage; one file per stage: :mod:`.info`, :mod:`.cameras`,
:mod:`.draws`, :mod:`.triplets`, :mod:`.hypotheses`, :mod:`.refinement`; the layout in
:mod:`.blueprint`; every entity path and timeline name, which both use, in
:mod:`.entities`), ``check_recording`` validates a file, ``serve_recording`` starts the
rerun web viewer on 127.0.0.1 for it, ``serve_live`` for a live stream (:mod:`.server`).

Frames and units: everything 3D is in the scene's world frame (a table frame, z up), mm.
Cameras follow OpenCV (x right, y down, z forward). Our pixel convention puts the centre
of the top-left pixel at (0, 0); rerun puts it at (0.5, 0.5), so every 2D position is
logged shifted by +0.5 px and the pinholes' principal points likewise (see
:func:`.common.rr_px`, :func:`.common.rr_K`): an overlay sits exactly on the pixel it names.

Timelines (``sequence``; each stage resets the time afterwards, so nothing leaks):
    ``draw``        position in ``trace.draws`` (stages 1-3 of one u1 in full)
    ``triplet``     rank of a triplet by SNR (every traced triplet, best first)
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
                                       over the drawn c's (normalised as in
                                       :mod:`episurf_viz.view.draws`), heat colours over
                                       3 decades of the draw's maximum (below: left out)
    ``world/cams/v{i}/crop/u2``        Points2D [draw]: core's valid u2s, by x_err
    ``world/cams/v{i}/full``           Pinhole (K, full image size)
    ``world/cams/v{i}/full/rgb``       EncodedImage (JPEG), the full image
    ``world/cams/v{i}/full/crop_box``  Boxes2D, where the crop lies in the full image
    ``world/gt``, ``world/gt/mesh``    Transform3D world_T_obj (GT) + Mesh3D (green)
    ``world/estimate``, ``.../mesh``   Transform3D of the result + Mesh3D (blue)
    ``world/draw/surface``             Transform3D: GT pose if known, else the estimate
    ``world/draw/surface/p_c``         Points3D [draw]: surface samples (object frame)
                                       coloured by p(c | u1), log scale over 3 decades
                                       (likelier samples also drawn larger)
    ``world/draw/surface/c``           Points3D [draw]: the drawn c's (one palette colour each)
    ``world/draw/ray1``                LineStrips3D [draw]: ray of u1
    ``world/draw/ray2``                LineStrips3D [draw]: rays of the valid u2s, past x
                                       (their c's colour)
    ``world/draw/x``                   Points3D [draw]: core's valid x's, coloured by x_err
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

Colours, the heat map and the error scale (green 0 -> yellow at 5 % of the diameter ->
red from 10 %; grey without GT) come from :mod:`episurf_viz.view.style`, shared with the
viser debugger.

"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from episurf_viz.rerun.binary import rerun_binary
    from episurf_viz.rerun.recording import (
        APP_ID,
        STAGES,
        LiveRecording,
        check_recording,
        recording_id,
        write_recording,
    )
    from episurf_viz.rerun.server import (
        RerunServer,
        free_port,
        port_free,
        serve_live,
        serve_recording,
    )

#: each name of the package, by its module: imported when first used, so that serving the
#: web viewer (:mod:`.server`) does not import the rerun SDK and the view model with it.
_LAZY = {
    "APP_ID": "recording",
    "STAGES": "recording",
    "LiveRecording": "recording",
    "check_recording": "recording",
    "recording_id": "recording",
    "write_recording": "recording",
    "rerun_binary": "binary",
    "RerunServer": "server",
    "free_port": "server",
    "port_free": "server",
    "serve_live": "server",
    "serve_recording": "server",
}

__all__ = [
    "APP_ID",
    "STAGES",
    "LiveRecording",
    "RerunServer",
    "check_recording",
    "free_port",
    "port_free",
    "recording_id",
    "rerun_binary",
    "serve_live",
    "serve_recording",
    "write_recording",
]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
