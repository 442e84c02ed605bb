"""The interactive viser debugger of one traced run (``episurf-viz scene``): a thin
renderer of the view model (:mod:`episurf_viz.view`).

The scene is the world frame in mm (a table frame with z up for the sample scenes): the
cameras as frustums showing their crops, the object mesh at the GT pose and at the
estimate, the triangulated points, and one group of nodes per stage that the Stage buttons
choose. One file per stage panel (:mod:`.scene`, :mod:`.draws`, :mod:`.triplets`,
:mod:`.hypotheses`, :mod:`.refinement`, :mod:`.result`); the life cycle in :mod:`.app`,
worker threads in :mod:`.workers`, saving in :mod:`.export`, camera geometry in
:mod:`.geom`.

Typical use::

    sr = run_scene(1)
    dbg = ViserDebugger(sr, port=8080)
    print(dbg.url)
    dbg.select("Hypothesis")     # what clicking the Stage button does
    dbg.wait()                   # until Ctrl+C (KeyboardInterrupt reaches the caller)
    dbg.stop()

GUI values can be set from Python (``dbg.gui["draw_slider"].value = 2`` runs the same
callbacks in the calling thread).
"""

from __future__ import annotations

from episurf_viz.viser.app import LAYERS, PANELS, STAGES, ViserDebugger, pose_of_handle
from episurf_viz.viser.export import unique_path

__all__ = ["LAYERS", "PANELS", "STAGES", "ViserDebugger", "pose_of_handle", "unique_path"]
