"""What the ``scene`` command hands the viser debugger's Re-run folder: the dataset's scenes,
groups and instances to choose from, and the re-run itself (``run_scene`` with the shown
run's dataset, model, device and config, seed and mask samples replaced).

The debugger never opens the dataset or runs the estimator itself; it calls these::

    actions = scene_actions(sr)
    ViserDebugger(sr, actions=actions)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from core.data.groups import linked_instances, scene_groups
from episurf_viz.run.live import LiveFeed, LiveTrace
from episurf_viz.run.scene_run import (
    RunCache,
    SceneRun,
    estimate_scene,
    prepare_scene,
    run_scene,
)
from episurf_viz.run.threads import reapply


class InstanceChoice(NamedTuple):
    """A linked instance of a group: its GT index, object id and number of views."""

    gt_id: int
    obj_id: int
    n_views: int


@dataclass(frozen=True)
class RerunRequest:
    """What to re-run: an instance (``instance``: its GT index; None: the group's first) and
    the seed and number of mask samples (u1 draws)."""

    scene_id: int
    group: int
    instance: int | None
    seed: int
    n_mask_samples: int


@dataclass(frozen=True)
class SceneActions:
    """The Re-run folder's choices and its action.

    Attributes:
        scene_ids: the dataset's scenes.
        groups: ``groups(scene_id)``: that scene's multi-view group ids.
        instances: ``instances(scene_id, group_id)``: the group's linked instances.
        rerun: ``rerun(request, progress, watch=None)``: a new traced run (``progress(stage)``
            is called at each estimator stage, from the calling thread; ``watch(live)`` with a
            live view of the run after each stage, ``SceneRun.live``, from a feed thread).
    """

    scene_ids: tuple[int, ...]
    groups: Callable[[int], list[int]]
    instances: Callable[[int, int], list[InstanceChoice]]
    rerun: Callable[..., SceneRun]


def scene_actions(sr: SceneRun, cache: RunCache | None = None) -> SceneActions:
    """The actions for a debugger that shows ``sr``: re-runs use its dataset, split, model,
    device, number of traced draws and config (the request's seed and mask samples
    replaced), and the torch threads idle at the re-run's start (``--threads auto``). The
    re-runs reuse ``cache`` (:class:`episurf_viz.run.scene_run.RunCache`, the one the run was
    made with; default one holding the run's dataset and model): another seed or draw count
    costs stages 2-6 only."""
    ds = sr.dataset
    if cache is None:
        cache = RunCache(ds)
        cache.keep_model(sr.model, sr.model_spec, sr.request.seed)

    def groups(scene_id: int) -> list[int]:
        return [g.group_id for g in scene_groups(ds, int(scene_id))]

    def instances(scene_id: int, group_id: int) -> list[InstanceChoice]:
        grp = next(g for g in scene_groups(ds, int(scene_id)) if g.group_id == int(group_id))
        return [InstanceChoice(i.gt_id, i.obj_id, len(i.im_ids)) for i in linked_instances(ds, grp)]

    def rerun(
        req: RerunRequest,
        progress: Callable[[str], None],
        watch: Callable[[SceneRun], None] | None = None,
    ) -> SceneRun:
        reapply()
        cfg = dataclasses.replace(sr.config, seed=req.seed, n_mask_samples=req.n_mask_samples)
        request = dataclasses.replace(
            sr.request,
            scene_id=int(req.scene_id),
            dataset=ds.root,
            split=ds.split_path.name,
            group=req.group,
            obj_id=None,
            instance=req.instance,
            detections=None,  # a re-run is of a GT instance
            detection=None,
            link_set=None,
            model=sr.model_spec,
            seed=req.seed,
            device=str(sr.run.problem.device),
            draws=max(len(sr.trace.draws), 1),
            config=cfg,
        )
        command = f"{sr.command.split(' (re-run')[0]} (re-run from the viser GUI)"
        if watch is None:
            return run_scene(request, progress=progress, command=command, cache=cache)
        inputs = prepare_scene(request, progress, cache)
        trace = LiveTrace(draws_wanted=request.draws)
        feed = LiveFeed(inputs, trace, command, [watch])
        try:
            return estimate_scene(
                inputs, progress=progress, command=command, cache=cache, trace=trace
            )
        finally:
            feed.close()

    return SceneActions(tuple(int(s) for s in ds.scene_ids), groups, instances, rerun)
