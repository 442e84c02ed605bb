"""The interactive viser debugger of one traced run (``episurf-viz scene``): a thin
renderer of the view model (:mod:`episurf_viz.view`).

The scene is the world frame in mm (a table frame with z up for the sample scenes): the
cameras as frustums showing their crops, the object mesh at the GT pose and at the
estimate, the triangulated points, and one group of nodes per stage that the Stage buttons
choose. One file per panel, each built from a small context (:mod:`.context`) and owning a
dataclass of its handles: :mod:`.scene` (shared nodes, Layers), :mod:`.draws` (the draws
stage, Draw), :mod:`.probe`, :mod:`.triplets`, :mod:`.hypotheses`, :mod:`.refinement`,
:mod:`.result` (Result, Masks), :mod:`.rerun_panel`, :mod:`.export` (Share); shared
constants and node helpers in :mod:`.common`; the life cycle in :mod:`.app`, the play
thread in :mod:`.workers`, camera geometry and the first view in :mod:`.geom`.

Typical use::

    sr = run_scene(SceneRequest(1))
    dbg = ViserDebugger(sr, port=8080, actions=scene_actions(sr))  # actions: the Re-run folder
    print(dbg.url)
    dbg.select("Hypothesis")     # what clicking the Stage button does
    dbg.wait()                   # until Ctrl+C (KeyboardInterrupt reaches the caller)
    dbg.stop()

GUI values can be set from Python (``dbg.draw_panel.handles.stepper.slider.value = 2`` runs
the same callbacks in the calling thread).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger
    from episurf_viz.viser.common import LAYERS, PANELS, STAGES, pose_of_handle
    from episurf_viz.viser.export import unique_path

#: each name of the package, by its module: imported when first used, so that a light
#: module of the package (:mod:`.progress`, the page served before the run's inputs are
#: read) does not import the estimator and the view model with it.
_LAZY = {
    "ViserDebugger": "app",
    "LAYERS": "common",
    "PANELS": "common",
    "STAGES": "common",
    "pose_of_handle": "common",
    "unique_path": "export",
}

__all__ = ["LAYERS", "PANELS", "STAGES", "ViserDebugger", "pose_of_handle", "unique_path"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
