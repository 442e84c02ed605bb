"""What a debugger shows of one instance: its inputs, read and checked, and a traced run.

Data flows one way: dataset -> crops -> model -> estimator stages -> trace -> sinks
(the rerun recording, the viser scene). :func:`prepare_scene` reads and checks everything a
run needs (the dataset's files of the instance, the model, the crops: a one-line
:class:`~core.errors.DataError` on bad input, before any long work, and the dataset before
torch is imported); :func:`estimate_scene` runs the estimator on it; :func:`run_scene` does
both. Sinks read a :class:`SceneRun` and never call back into the estimator except for
on-demand probes (``run.draw``).

A run may also start from one detection of a detections file (``detections``, ``detection``):
its crop (:func:`core.data.crops.detection_crop_view`) as a one-view crop set, estimated by the
single-view method, with the GT of the instance it matches (box IoU >= 0.5) for the errors and
the diagnostics, or without GT when it matches none.
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from core import __version__
from core.data.bop import BopDataset, Scene
from core.data.crops import (
    CropSet,
    CropView,
    detection_crop_affine,
    detection_crop_view,
    make_crop_set,
    ray_cast_coords,
    select_instance,
)
from core.data.groups import LinkedInstance, ViewGroup, scene_groups
from core.errors import DataError
from core.trace import MemoryTrace
from episurf_viz.run.models import load_model, resolve_model_spec
from episurf_viz.run.paths import sample_scenes_path
from episurf_viz.run.request import SceneRequest
from episurf_viz.run.versions import dependency_versions

if TYPE_CHECKING:  # torch and the estimator are imported once the inputs are checked
    from core.config import EstimatorConfig
    from core.estimator.estimate import Run
    from core.models.base import CorrespondenceModel
    from core.models.cache import KeysCache, OutputsCache
    from episurf_viz.run.detection_matching import MatchedDetection
    from episurf_viz.run.linked_set import LinkedDetections


@dataclass
class SceneRun:
    """Everything a viewer shows for one instance: the prepared inputs (:class:`SceneInputs`,
    read through its properties: ``sr.crops`` is ``sr.inputs.crops``) and the traced estimate.

    Attributes:
        inputs: the run's request and what was read and built from it.
        run: the estimator run (result, problem for probes), or None for a live view of an
            estimate still running (:meth:`live`); ``trace``: every artifact (so far).
        command: the command line that reproduces this run; ``version``: package version;
        ``versions``: the installed versions of the packages that shape a run
        (:func:`episurf_viz.run.versions.dependency_versions`), stored in every recording.
    """

    inputs: SceneInputs
    run: Run | None
    trace: MemoryTrace
    command: str
    version: str = __version__
    versions: dict[str, str] = field(default_factory=dependency_versions)

    @classmethod
    def live(cls, inputs: SceneInputs, trace: MemoryTrace, command: str) -> SceneRun:
        """A view of an estimate still running: the artifacts ``trace`` holds now (a copy of
        its list, so that the estimate can go on emitting), no run yet."""
        so_far = MemoryTrace(draws_wanted=list(trace.draw_indices))
        so_far.artifacts = list(trace.artifacts)
        return cls(inputs, None, so_far, command)

    @property
    def done(self) -> bool:
        """Whether the estimate has finished (False for a live view, :meth:`live`)."""
        return self.run is not None

    # the inputs, read through (one source: ``inputs``)
    @property
    def request(self) -> SceneRequest:
        return self.inputs.request

    @property
    def dataset(self) -> BopDataset:
        return self.inputs.dataset

    @property
    def scene_id(self) -> int:
        return self.inputs.scene_id

    @property
    def group(self) -> ViewGroup:
        return self.inputs.group

    @property
    def instance(self) -> LinkedInstance:
        return self.inputs.instance

    @property
    def crops(self) -> CropSet:
        return self.inputs.crops

    @property
    def model(self) -> CorrespondenceModel:
        return self.inputs.model

    @property
    def model_spec(self) -> str:
        return self.inputs.model_spec

    @property
    def config(self) -> EstimatorConfig:
        return self.inputs.config

    @property
    def detection(self) -> MatchedDetection | None:
        return self.inputs.detection

    @property
    def linked(self) -> LinkedDetections | None:
        return self.inputs.linked

    @property
    def preset(self) -> str:
        return self.inputs.preset

    @property
    def diameter(self) -> float:
        return self.inputs.diameter


@dataclass
class SceneInputs:
    """One run's request and its inputs, read and checked by :func:`prepare_scene`.

    Attributes:
        request: what was asked (:class:`episurf_viz.run.request.SceneRequest`).
        dataset: the dataset; ``group``; ``instance``: the linked instance.
        crops: its linked crops; ``model``: the correspondence model, loaded on the request's
        device; ``model_spec``: the resolved ``--model`` value it came from (``oracle`` or a
        file); ``config``: the estimator's parameters (its preset's name: :attr:`preset`).
        detection: the detection whose crop the run estimates, with the GT instance it
        matches (``gt_id`` -1: none, and the crops have no GT), or None for a GT-crop run.
        linked: the detections, their linking and the chosen set of a linked run
        (:mod:`episurf_viz.run.linked_run`; the crops are the set's), else None.
    """

    request: SceneRequest
    dataset: BopDataset
    group: ViewGroup
    instance: LinkedInstance
    crops: CropSet
    model: CorrespondenceModel
    model_spec: str
    config: EstimatorConfig
    detection: MatchedDetection | None = None
    linked: LinkedDetections | None = None

    @property
    def scene_id(self) -> int:
        return self.instance.scene_id

    @property
    def device(self) -> str:
        return self.request.device

    @property
    def preset(self) -> str:
        """The preset whose parameters ``config`` has (``reference``, ``best``, ``fast``), or
        ``custom`` (:func:`core.config.preset_name`)."""
        from core.config import preset_name

        return preset_name(self.config)

    @property
    def diameter(self) -> float:
        return self.dataset.object(self.crops.obj_id).diameter


@dataclass
class RunCache:
    """What the runs of one session reuse (the command's run and the debugger's re-runs): the
    opened dataset (meshes and files read once), the loaded model, and that model's outputs
    per set of crops and keys per object (:mod:`core.models.cache`). A re-run of the same
    instance with another seed or draw count then computes stages 2-6 only, and gets what a
    fresh command gets, bit for bit. Filled by the first :func:`prepare_scene` and
    :func:`estimate_scene` that are given it.

    Attributes:
        dataset: the dataset (None: not opened yet).
        model: the model, loaded from ``model_spec`` with ``seed`` (the oracle's outputs
            depend on its seed; a learned model's do not).
    """

    dataset: BopDataset | None = None
    model: CorrespondenceModel | None = None
    model_spec: str = ""
    seed: int = 0
    outputs: OutputsCache = field(default_factory=dict)
    keys: KeysCache = field(default_factory=dict)

    def model_for(self, spec: str, seed: int) -> CorrespondenceModel | None:
        """The kept model when it is the one ``spec`` and ``seed`` load, else None."""
        if spec != self.model_spec or (spec == "oracle" and seed != self.seed):
            return None
        return self.model

    def keep_model(self, model: CorrespondenceModel, spec: str, seed: int) -> None:
        """Keep a newly loaded model (and forget the outputs and keys of the last one)."""
        self.model, self.model_spec, self.seed = model, spec, seed
        self.outputs.clear()
        self.keys.clear()


def prepare_scene(
    request: SceneRequest,
    progress: Callable[[str], None] | None = None,
    cache: RunCache | None = None,
) -> SceneInputs:
    """Open the dataset, select the request's instance, read its files, load the model,
    build the crops.

    DataError (one line) on the first problem, in that order: the dataset, the detections
    file, and the instance's files (cameras, GT, mesh) before torch is imported, then the
    device and the model (a file is read weights-only), then the crops. ``progress`` is called
    with ``select instance`` and ``crops``. With ``request.detections`` the run is of
    detection ``request.detection`` (default the highest-scoring one, the first of equals;
    :func:`choose_detection`) instead of a GT instance (``group``, ``obj_id`` and ``instance``
    unused). ``cache``: the dataset and model of an earlier run to use instead of opening and
    loading them again (:class:`RunCache`).
    """
    say = progress or (lambda _s: None)
    r = request
    ds = cache.dataset if cache is not None else None
    if ds is None:
        ds = BopDataset(r.dataset or sample_scenes_path(), split=r.split)
        if cache is not None:
            cache.dataset = ds
    say("select instance")
    match = None
    if r.detections is not None:
        match = choose_detection(ds, r.scene_id, Path(r.detections), r.detection)
        grp, inst = _detection_instance(ds, match)
    else:
        grp, inst = select_instance(
            ds, r.scene_id, group=r.group, obj_id=r.obj_id, instance=r.instance
        )
    scene = ds.scene(inst.scene_id)
    for im_id in inst.im_ids:
        scene.camera(im_id)
        scene.gt(im_id)
    ds.mesh(inst.obj_id)
    check_device(r.device)
    spec = resolve_model_spec(r.model, ds)
    if spec == "oracle" and match is not None and match.gt_id < 0:
        raise DataError(
            f"--detection {match.index} of scene {r.scene_id:06d} matches no GT instance "
            "(a false positive) and the oracle model needs one; pass a learned --model"
        )
    mdl = cache.model_for(spec, r.seed) if cache is not None else None
    if mdl is None:
        mdl = load_model(spec, ds, seed=r.seed, device=r.device)
        if cache is not None:
            cache.keep_model(mdl, spec, r.seed)
    say("crops")
    config = r.estimator_config()
    if match is None:
        crops = make_crop_set(ds, inst, **config.crop_options())
    else:
        crops = detection_crop_set(ds, match, grp.group_id)
    return SceneInputs(r, ds, grp, inst, crops, mdl, spec, config, detection=match)


def check_device(device: str) -> None:
    """DataError (one line) for a CUDA device on a machine without CUDA."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise DataError(f"--device {device}: CUDA is not available on this machine")


def choose_detection(
    dataset: BopDataset, scene_id: int, path: Path, index: int | None
) -> MatchedDetection:
    """Detection ``index`` of scene ``scene_id`` in the detections file ``path`` (its index
    among the scene's detections, file order; None: the highest-scoring one, the first of
    equals), matched to its image's GT (:func:`episurf_viz.run.detection_matching.match_image`).

    The whole file is read and checked first (RLE masks included); DataError (one line) for
    a bad file, a scene with no detections in it, or an index out of range."""
    from core.data.detections import read_detections, target_counts
    from episurf_viz.run.detection_matching import match_image, scene_detections

    dataset.scene(scene_id)  # a clear error for a scene the dataset does not have
    mine = scene_detections(read_detections(path, dataset, check_masks=True), scene_id)
    if not mine:
        raise DataError(f"--detections {path} has no detections of scene {scene_id:06d}")
    if index is None:
        index = max(range(len(mine)), key=lambda k: (mine[k].score, -k))
    elif not 0 <= index < len(mine):
        raise DataError(
            f"--detection {index}: scene {scene_id:06d} has {len(mine)} detections in "
            f"{path}, 0 to {len(mine) - 1} (see 'episurf-viz info --detections')"
        )
    im_id = mine[index].im_id
    same_image = [(k, d) for k, d in enumerate(mine) if d.im_id == im_id]
    matches = match_image(dataset.scene(scene_id), im_id, same_image, target_counts(dataset))
    return next(m for m in matches.detections if m.index == index)


def _detection_instance(
    dataset: BopDataset, match: MatchedDetection
) -> tuple[ViewGroup, LinkedInstance]:
    """The view group holding a detection's image, and the detection as a one-view instance
    (GT index the instance it matches, -1 for none)."""
    d = match.detection
    groups = scene_groups(dataset, d.scene_id)
    grp = next((g for g in groups if d.im_id in g.im_ids), groups[0])
    inst = LinkedInstance(d.scene_id, grp.group_id, match.gt_id, d.obj_id, (d.im_id,))
    return grp, inst


def detection_crop_set(dataset: BopDataset, match: MatchedDetection, group_id: int) -> CropSet:
    """A detection's crop (:func:`core.data.crops.detection_crop_view`: the reference's
    detection crop, 224 px, bilinear) as a one-view crop set; with the GT of the instance it
    matches (:func:`add_crop_gt`), else without GT (``world_T_obj`` None)."""
    d = match.detection
    scene = dataset.scene(d.scene_id)
    view = detection_crop_view(scene, d)
    world_T_obj = None
    if match.gt_id >= 0:
        add_crop_gt(view, scene, match.gt_id)
        world_T_obj = view.world_T_cam @ view.cam_T_obj
    return CropSet(
        scene_id=d.scene_id,
        group_id=group_id,
        gt_id=match.gt_id,
        obj_id=d.obj_id,
        views=[view],
        world_T_obj=world_T_obj,
    )


def add_crop_gt(view: CropView, scene: Scene, gt_id: int) -> None:
    """Fill a detection crop's GT fields from GT instance ``gt_id`` of its image, as
    :func:`core.data.crops.make_crop_view` computes them for a GT crop: the pose, the amodal
    mask and object coordinates by ray casting through the crop's pixel centres (``K_crop``),
    and the dataset's visible mask resampled (nearest) by the crop's map, limited to the
    amodal mask."""
    import cv2

    gt = scene.gt(view.im_id)[gt_id]
    res = view.res
    view.gt_id = gt_id
    view.cam_T_obj = gt.cam_T_obj
    mesh = scene.dataset.mesh(gt.obj_id)
    view.mask_full, view.obj_coords = ray_cast_coords(mesh, gt.cam_T_obj, view.K_crop, res, res)
    A = detection_crop_affine(view.detection.bbox, res)
    visib = scene.mask_visib(view.im_id, gt_id).astype(np.uint8)
    warped = cv2.warpAffine(
        visib, A[:2], (res, res), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
    )
    view.mask_visib = (warped > 0) & view.mask_full


def estimate_scene(
    inputs: SceneInputs,
    progress: Callable[[str], None] | None = None,
    command: str | None = None,
    cache: RunCache | None = None,
    trace: MemoryTrace | None = None,
) -> SceneRun:
    """Run the estimator on prepared inputs with a full trace (the request's ``draws`` draws
    in full).

    ``progress`` is called with each stage's name; ``command``: the command line recorded
    (default: this process's ``episurf-viz`` arguments); ``cache``: the model's outputs and
    keys of earlier runs with the same model (:class:`RunCache`); ``trace``: an empty trace
    to fill (one that tells listeners of each artifact, :class:`episurf_viz.run.live.LiveTrace`;
    default a new :class:`core.trace.MemoryTrace` of the request's draws)."""
    from core.estimator.estimate import estimate_pose

    if trace is None:
        trace = MemoryTrace(draws_wanted=inputs.request.draws)
    run = estimate_pose(
        inputs.crops,
        inputs.model,
        inputs.dataset,
        config=inputs.config,
        trace=trace,
        device=inputs.device,
        progress=progress,
        keys_cache=None if cache is None else cache.keys,
        outputs_cache=None if cache is None else cache.outputs,
    )
    cmd = command or " ".join(shlex.quote(a) for a in ["episurf-viz", *sys.argv[1:]])
    return SceneRun(inputs, run, trace, cmd)


def run_scene(
    request: SceneRequest,
    progress: Callable[[str], None] | None = None,
    command: str | None = None,
    cache: RunCache | None = None,
) -> SceneRun:
    """:func:`prepare_scene`, then :func:`estimate_scene` (with ``cache`` both)."""
    inputs = prepare_scene(request, progress, cache)
    return estimate_scene(inputs, progress=progress, command=command, cache=cache)
