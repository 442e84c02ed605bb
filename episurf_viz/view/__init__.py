"""The view model: everything both viewers display, computed once from a scene run (numpy
only; no rerun or viser import).

One module per stage: :mod:`.detections` (a linked-set run's detections), :mod:`.scene`
(cameras, masks, meshes, poses, the x cloud), :mod:`.draws` (stages 1-3 of one u1),
:mod:`.triplets` (stage 4), :mod:`.hypotheses` (stage 5), :mod:`.refinement` (stage 6),
:mod:`.summary` (the result); :mod:`.style` holds every colour, the heat map and the one
error scale. The rerun recording (``episurf_viz.rerun``) and the viser debugger
(``episurf_viz.viser``) only render it.

Typical use::

    vm = build_view(sr)
    dv = vm.draw(0)                 # DrawView of draw 0 (traced, or recomputed exactly)
    vm.hypotheses.order[0] == sr.trace.one(Hypotheses).best
"""

from __future__ import annotations

from dataclasses import dataclass

from core.trace import Correspondences, Draw, Hypotheses, MaskSamples, Refinement, Triplets
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.view.detections import DetectionsView, build_detections
from episurf_viz.view.draws import DrawView, draw_view
from episurf_viz.view.hypotheses import HypothesesView, build_hypotheses
from episurf_viz.view.refinement import RefinementView, build_refinement
from episurf_viz.view.scene import SceneView, build_scene, viewable
from episurf_viz.view.triplets import TripletsView, build_triplets

__all__ = ["RunView", "build_view", "ready_stages", "viewable", "DrawView", "SceneView"]


#: the 3D stages, in order (``masks`` is stage 1's u1 draws on the mask probabilities,
#: ``draws`` stages 2-3 of each u1).
STAGES = ("masks", "draws", "triplets", "hypotheses", "refinement", "result")
#: the artifact that a live view needs before it can show a stage (the others need the
#: finished run: ``refinement`` moves the estimate's mesh, ``result`` is the estimate).
STAGE_NEEDS = {
    "masks": MaskSamples,
    "draws": Correspondences,
    "triplets": Triplets,
    "hypotheses": Hypotheses,
}


def ready_stages(sr: SceneRun) -> tuple[str, ...]:
    """The 3D stages a view of ``sr`` can show: all of them once the run is done, else those
    whose artifact (:data:`STAGE_NEEDS`) the trace holds, in order."""
    if sr.done:
        return STAGES
    return tuple(s for s in STAGES if s in STAGE_NEEDS and sr.trace.get(STAGE_NEEDS[s]) is not None)


@dataclass
class RunView:
    """The whole view model of one scene run.

    Attributes:
        sr: the run (or a live view of one still running: ``sr.done`` False); ``scene``:
        the static part; ``traced``: the trace's draws (in order); ``n_draws``: every draw
        of the run (any can be shown: untraced ones are recomputed exactly from the run's
        uniforms; while it runs, the traced ones); ``stages``: the 3D stages that can be
        shown (:func:`ready_stages`); ``triplets``, ``hypotheses``, ``refinement``: per
        stage, None where the run has no such stage (single view); ``detections``: the
        Detections stage of a linked-set run (:mod:`.detections`), else None.
    """

    sr: SceneRun
    scene: SceneView
    traced: list[Draw]
    n_draws: int
    triplets: TripletsView | None
    hypotheses: HypothesesView | None
    refinement: RefinementView | None
    detections: DetectionsView | None = None
    stages: tuple[str, ...] = STAGES

    def draw_artifact(self, k: int) -> Draw:
        """Draw ``k`` of the run (0 <= k < ``n_draws``): the trace's if it was recorded."""
        for d in self.traced:
            if d.index == k:
                return d
        if self.sr.run is None:
            raise LookupError(f"draw {k} is not traced; untraced draws once the run is done")
        return self.sr.run.draw(index=k)

    def draw(self, k: int) -> DrawView:
        """The view model of draw ``k`` of the run."""
        return draw_view(self.scene, self.draw_artifact(k))

    def traced_views(self) -> list[DrawView]:
        """The view model of every traced draw, in trace order."""
        return [draw_view(self.scene, d) for d in self.traced]

    def probe(self, view: int, pix: tuple[int, int]) -> DrawView:
        """A live probe of crop pixel ``pix`` = (x, y) of ``view`` (core's ``Run.draw``; the
        run must be done)."""
        if self.sr.run is None:
            raise LookupError("a probe needs the finished run")
        return draw_view(self.scene, self.sr.run.draw(view=int(view), pix=tuple(pix)))


def build_view(sr: SceneRun) -> RunView:
    """The view model of a scene run (cheap: no draw is computed here), or of one still
    running (``sr.done`` False; it must be :func:`.scene.viewable`)."""
    tr = sr.trace
    scene = build_scene(sr)
    u1 = sr.run.u1_view if sr.run is not None else None
    return RunView(
        sr=sr,
        scene=scene,
        traced=tr.draws,
        n_draws=len(u1) if u1 is not None else len(tr.draws),
        triplets=build_triplets(tr.get(Triplets), tr.get(Correspondences), scene.gt_pose),
        hypotheses=build_hypotheses(tr.get(Hypotheses)),
        refinement=build_refinement(tr.get(Refinement)),
        detections=build_detections(sr),
        stages=ready_stages(sr),
    )
