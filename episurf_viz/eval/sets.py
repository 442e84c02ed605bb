"""The units of work of a run and their evaluator (:class:`SetEvaluator`): the instance sets
of a dataset (every GT-crop row of one set) and, with a detections file, the images of those
sets' view groups (:class:`ImageDetections`: the detection rows of one image's detections);
each unit's rows with their errors against every GT, its diagnostics and the seconds per
part."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from core.config import EstimatorConfig
from core.data.bop import BopDataset
from core.data.crops import CropSet, CropView, detection_crop_view, make_crop_set
from core.data.detections import Detection, gt_detection, read_detections, target_counts
from core.data.groups import LinkedInstance, ViewGroup, dataset_groups, linked_instances
from core.data.surface import KeysCache
from core.errors import DataError
from core.estimator.depth_refine import depth_refine
from core.estimator.estimate import estimate_pose
from core.estimator.multiview_refine import refine_over_views
from core.estimator.problem import Normalisers
from core.estimator.stages import timed
from core.estimator.surfemb_single_view import SurfEmbEstimate, surfemb_single_view
from core.metrics.pose_errors import mspd, mssd, symmetric_pixels, symmetric_points, vsd
from core.metrics.recall import VSD_DELTA_TLESS, VSD_TAUS, valid_gt_mask
from core.metrics.symmetry import symmetry_transforms
from core.trace import MemoryTrace
from episurf_viz.eval.diagnostics import stage_diagnostics
from episurf_viz.eval.settings import (
    DEPTH_VARIANTS,
    DETECTION_VARIANTS,
    SINGLE_VIEW_VARIANTS,
    VARIANTS,
    EvalSettings,
)


def list_sets(ds: BopDataset, scenes: list[int] | None, views: int) -> list[LinkedInstance]:
    """Every linked instance set of every view group of the chosen scenes."""
    if scenes:
        missing = sorted(set(scenes) - set(ds.scene_ids))
        if missing:
            raise DataError(f"--scenes: no scene {missing[0]:06d} in {ds.split_path}")
    out = []
    for g in dataset_groups(ds, n_views=views):
        if scenes and g.scene_id not in scenes:
            continue
        out.extend(linked_instances(ds, g))
    return out


@dataclass(frozen=True)
class ImageDetections:
    """The detection rows' unit of work: one image and the detections in it.

    Attributes:
        scene_id, group_id, im_id: the image and the view group it belongs to.
        indices: the entries of the detections file in this image, in file order (may be
            empty: the image's targets are then misses).
    """

    scene_id: int
    group_id: int
    im_id: int
    indices: tuple[int, ...]


Unit = LinkedInstance | ImageDetections
"""What a run evaluates one at a time (a record each)."""


def set_id(inst: Unit) -> str:
    """A unit's id (the key of its records): ``<scene, 6 digits>-<group>-<GT index>`` for an
    instance set, ``<scene, 6 digits>-<group>-image<im_id>`` for an image's detections."""
    if isinstance(inst, ImageDetections):
        return f"{inst.scene_id:06d}-{inst.group_id}-image{inst.im_id}"
    return f"{inst.scene_id:06d}-{inst.group_id}-{inst.gt_id}"


def detection_units(
    ds: BopDataset, detections: list[Detection], sets: list[LinkedInstance], views: int
) -> list[ImageDetections]:
    """One :class:`ImageDetections` per image of the view groups of ``sets`` (the images the
    GT-crop rows cover), in group and image order, each with its detections' indices."""
    groups = {(s.scene_id, s.group_id) for s in sets}
    by_image: dict[tuple[int, int], list[int]] = {}
    for i, d in enumerate(detections):
        by_image.setdefault((d.scene_id, d.im_id), []).append(i)
    out = []
    for g in dataset_groups(ds, n_views=views):
        if (g.scene_id, g.group_id) in groups:
            for im_id in g.im_ids:
                idx = tuple(by_image.get((g.scene_id, im_id), ()))
                out.append(ImageDetections(g.scene_id, g.group_id, im_id, idx))
    return out


_CPU = torch.device("cpu")


class Profile:
    """Seconds spent per part of a set's evaluation (``with prof("part"): ...`` adds up)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, part: str):
        return timed(self.seconds, part, _CPU)

    def add(self, part: str, seconds: float) -> None:
        self.seconds[part] = self.seconds.get(part, 0.0) + seconds

    def add_estimate(self, what: str, timings: dict[str, float], total: float) -> None:
        """An estimate's own stage timings as ``what/<stage>`` (the rest as ``what/other``)."""
        for stage, t in timings.items():
            self.add(f"{what}/{stage}", t)
        self.add(f"{what}/other", max(0.0, total - sum(timings.values())))


class SetEvaluator:
    """Estimates and scores instance sets (one per worker process)."""

    def __init__(self, settings: EvalSettings):
        from episurf_viz.scene_run import load_model

        self.s = settings
        self.ds = BopDataset(settings.dataset, split=settings.split)
        self.model = load_model(settings.model, self.ds, seed=settings.seed)
        self.cfg = EstimatorConfig.from_dict(json.loads(settings.config))
        self._renderers: dict[tuple[int, int], Any] = {}
        # per GT of the current set, (im_id, gt_id): its symmetric model points and pixels and
        # its depth render, the same for every variant's rows
        self._gt: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor, np.ndarray]] = {}
        self._sensor_depth: dict[int, np.ndarray] = {}  # the set's depth images, read once
        self._normalisers = Normalisers()  # the set's crops, estimated together and alone
        self._keys: KeysCache = {}  # the model's keys of each object's surface samples
        self._groups: dict[tuple[int, int], ViewGroup] | None = None  # (scene, group) -> group
        self.detections: list[Detection] = (
            read_detections(settings.detections, self.ds) if settings.detections else []
        )
        self._targets: dict[tuple[int, int, int], int] | None = None  # inst_count per target

    def _renderer(self, w: int, h: int):
        from core.synth.render_gl import GLRenderer

        if (w, h) not in self._renderers:
            self._renderers[(w, h)] = GLRenderer(w, h)
        return self._renderers[(w, h)]

    def run(self, inst: Unit) -> dict[str, Any]:
        """Rows of every variant, errors, diagnostics and the profile of one unit (JSON-able):
        an instance set's GT-crop rows, or an image's detection rows."""
        if isinstance(inst, ImageDetections):
            return self.run_detections(inst)
        want = set(self.s.variants)
        prof = Profile()
        with prof("crops"):
            crops = make_crop_set(self.ds, inst, **self.cfg.crop_options())
        out: dict[str, Any] = {
            "set": set_id(inst),
            "scene_id": inst.scene_id,
            "group_id": inst.group_id,
            "gt_id": inst.gt_id,
            "obj_id": inst.obj_id,
            "im_ids": list(inst.im_ids),
        }
        self._gt, self._sensor_depth, self._normalisers = {}, {}, Normalisers()
        trace = MemoryTrace(draws_wanted=0) if self.s.diagnostics and len(crops) > 1 else None
        if want & {"multi_view", "multi_view_refined"}:
            t0 = time.perf_counter()
            run = self._estimate(crops, trace)
            t_multi = time.perf_counter() - t0
            what = "multi_view" if len(crops) > 1 else "single_view"
            prof.add_estimate(f"{what} estimate", run.result.timings, t_multi)
            res = run.result
            out["time_multi_s"] = t_multi
            with prof("metrics"):
                out["multi_view"] = self._rows(crops, res.world_T_obj_unrefined, res.score, t_multi)
                out["multi_view_refined"] = self._rows(crops, res.world_T_obj, res.score, t_multi)
            if trace is not None:
                with prof("diagnostics"):
                    out["diagnostics"] = stage_diagnostics(crops, trace, res, self.ds)
        if want & set(SINGLE_VIEW_VARIANTS):
            self._single_view_rows(crops, want, out, prof)
        for v in VARIANTS:
            if v not in want:
                out.pop(v, None)
        out["profile"] = prof.seconds
        return out

    def _estimate(self, crops: CropSet, trace: MemoryTrace | None = None):
        """``estimate_pose`` with the worker's keys and the set's normalisers."""
        return estimate_pose(
            crops,
            self.model,
            self.ds,
            config=self.cfg,
            trace=trace,
            keys_cache=self._keys,
            normalisers=self._normalisers,
        )

    def _single_view_rows(self, crops: CropSet, want: set, out: dict, prof: Profile) -> None:
        """The GT-crop single-view rows, one row per crop each: SurfEmb (infer.py,
        :mod:`core.estimator.surfemb_single_view`) on the crop of the reference's GT
        "detection" of the instance in that view (the box of its visible mask,
        :func:`core.data.detections.gt_detection`, cropped by
        :func:`core.data.crops.detection_crop_view`), its depth refinement and the
        multi-view refinement of both over the set's views."""
        rows: dict[str, list] = {v: [] for v in SINGLE_VIEW_VARIANTS}
        for v in crops.views:
            with prof("crops"):
                det = gt_detection(self.ds, crops.scene_id, v.im_id, v.gt_id)
                view = detection_crop_view(self.ds.scene(crops.scene_id), det)
            one = replace(crops, views=[view])
            est, t_sv = self._surfemb(view, prof)
            starts = {"single_view": (view.world_T_cam @ est.cam_T_obj, t_sv)}
            if want & set(DEPTH_VARIANTS):
                t0 = time.perf_counter()
                with prof("depth refinement"):
                    cam_T_obj = self._depth_refined(view, est)
                starts["single_view_depth"] = (
                    view.world_T_cam @ cam_T_obj,
                    t_sv + time.perf_counter() - t0,
                )
            for name, (world, t) in starts.items():
                if name in want:
                    with prof("metrics"):
                        rows[name] += self._rows(one, world, est.score, t)
                refined = f"{name}_mv_refined"
                if refined in want:
                    t0 = time.perf_counter()
                    with prof("multi-view refinement of single-view"):
                        world_r, _ = refine_over_views(
                            self.ds,
                            crops,
                            self.model,
                            world,
                            self.cfg,
                            keys_cache=self._keys,
                            group_im_ids=self._group_im_ids(crops),
                        )
                    t_r = t + time.perf_counter() - t0
                    with prof("metrics"):
                        rows[refined] += self._rows(one, world_r, est.score, t_r)
        for name, r in rows.items():
            if name in want:
                out[name] = r

    def _surfemb(self, view: CropView, prof: Profile) -> tuple[SurfEmbEstimate, float]:
        """SurfEmb (infer.py) on one crop with the worker's keys, and its seconds."""
        t0 = time.perf_counter()
        est = surfemb_single_view(view, self.model, self.ds, self.cfg, keys_cache=self._keys)
        t = time.perf_counter() - t0
        prof.add_estimate("surfemb estimate", est.timings, t)
        return est, t

    def run_detections(self, unit: ImageDetections) -> dict[str, Any]:
        """The detection rows of one image (JSON-able): per detection, SurfEmb (infer.py) on
        its crop (:func:`core.data.crops.detection_crop_view`) and its depth refinement, each
        row with its errors against every GT of the detected object; ``targets``: every
        target object of the image with its GT indices and which are valid (BOP's
        ``inst_count`` most visible, :func:`core.metrics.recall.valid_gt_mask`), so that
        targets without a detection count as misses. Rows' ``time``: the detection's seconds
        (estimate, + depth refinement); ``image_time``: the detector's time of the image
        (where known) plus every detection's, as BOP's results files take it."""
        want = set(self.s.variants) & set(DETECTION_VARIANTS)
        prof = Profile()
        scene = self.ds.scene(unit.scene_id)
        valid = self._valid_gt(unit)
        self._gt, self._sensor_depth = {}, {}
        rows: dict[str, list] = {v: [] for v in DETECTION_VARIANTS if v in want}
        for i in unit.indices:
            with prof("crops"):
                view = detection_crop_view(scene, self.detections[i])
            one = CropSet(scene.scene_id, unit.group_id, -1, view.obj_id, [view], None)
            est, t_sv = self._surfemb(view, prof)
            poses = {"detections_single_view": (est.cam_T_obj, t_sv)}
            if "detections_single_view_depth" in want:
                t0 = time.perf_counter()
                with prof("depth refinement"):
                    cam_T_obj = self._depth_refined(view, est)
                poses["detections_single_view_depth"] = (cam_T_obj, t_sv + time.perf_counter() - t0)
            for name, (cam_T_obj, t) in poses.items():
                if name in want:
                    with prof("metrics"):
                        row = self._rows(one, view.world_T_cam @ cam_T_obj, est.score, t, valid)
                    rows[name] += [{**row[0], "detection": i}]
        det_time = {self.detections[i].time for i in unit.indices} - {-1.0}
        for r in rows.values():
            total = sum(row["time"] for row in r) + (max(det_time) if det_time else 0.0)
            for row in r:
                row["image_time"] = total
        gts = scene.gt(unit.im_id)
        targets = [
            {
                "obj_id": obj,
                "gt_ids": [g.gt_id for g in gts if g.obj_id == obj],
                "is_target": [g.gt_id in valid for g in gts if g.obj_id == obj],
            }
            for obj in sorted({g.obj_id for g in gts if g.gt_id in valid})
        ]
        return {
            "set": set_id(unit),
            "kind": "detections",
            "scene_id": unit.scene_id,
            "group_id": unit.group_id,
            "im_ids": [unit.im_id],
            "targets": targets,
            **rows,
            "profile": prof.seconds,
        }

    def _valid_gt(self, unit: ImageDetections) -> set[int]:
        """The GT indices of an image that are BOP targets (:func:`valid_gt_mask` with the
        dataset's ``inst_count``s, :func:`core.data.detections.target_counts`)."""
        if self._targets is None:
            self._targets = target_counts(self.ds)
        gts = self.ds.scene(unit.scene_id).gt(unit.im_id)
        counts = {
            obj: n
            for (sid, im, obj), n in self._targets.items()
            if (sid, im) == (unit.scene_id, unit.im_id)
        }
        mask = valid_gt_mask([g.obj_id for g in gts], [g.visib_fract for g in gts], counts)
        return {g.gt_id for g, m in zip(gts, mask, strict=True) if m}

    def _group_im_ids(self, crops: CropSet) -> tuple[int, ...]:
        """Every image of the view group of ``crops`` (the reference refines over them all)."""
        if self._groups is None:
            groups = dataset_groups(self.ds, n_views=self.s.views)
            self._groups = {(g.scene_id, g.group_id): g for g in groups}
        return self._groups[(crops.scene_id, crops.group_id)].im_ids

    def _depth_refined(self, view: CropView, est: SurfEmbEstimate) -> np.ndarray:
        """(4, 4) ``cam_T_obj`` (mm) of a SurfEmb estimate after SurfEmb's depth refinement
        (``infer_refine_depth.py``; the estimate itself where it finds no pixel to use)."""
        p = est.problem
        mesh = self.ds.mesh(p.obj_id)
        depth_render = self._renderer(p.r, p.r).depth_only([mesh], [est.cam_T_obj], view.K_crop)
        ref = depth_refine(
            est.cam_T_obj,
            p.mask_logits[0].cpu().numpy(),
            p.queries[0].reshape(p.r, p.r, -1).cpu().numpy(),
            view.K_crop,
            view.K,
            self._depth_image(view.scene_id, view.im_id),
            depth_render,
        )
        return ref.cam_T_obj

    def _depth_image(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W) sensor depth of an image of the current set, mm (read once per set)."""
        if im_id not in self._sensor_depth:
            self._sensor_depth[im_id] = self.ds.scene(scene_id).depth(im_id)
        return self._sensor_depth[im_id]

    def _rows(
        self,
        crops: CropSet,
        world_T_obj: np.ndarray,
        score: float,
        t: float,
        targets: set[int] | None = None,
    ) -> list:
        """One row per view, with its errors against every GT of the object in that image;
        ``is_target``: the GT is the set's instance, or (``targets`` given) among those GT
        indices."""
        rows = []
        scene = self.ds.scene(crops.scene_id)
        info = self.ds.object(crops.obj_id)
        mesh = self.ds.mesh(crops.obj_id)
        pts = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float64)
        syms = torch.tensor(symmetry_transforms(info))
        for v in crops.views:
            cam_T_obj = v.cam_T_world @ world_T_obj
            gts = [g for g in scene.gt(v.im_id) if g.obj_id == crops.obj_id]
            T = torch.tensor(cam_T_obj)[None]
            e_mssd, e_mspd, e_vsd = [], [], []
            w, h = v.image_size
            ren = self._renderer(w, h)
            depth_test = self._depth_image(crops.scene_id, v.im_id)
            d_est = ren.depth_only([mesh], [cam_T_obj], v.K)
            for g in gts:
                G = torch.tensor(g.cam_T_obj)
                key = (v.im_id, g.gt_id)
                K = torch.tensor(v.K)
                if key not in self._gt:
                    at_gt = symmetric_points(G, pts, syms)
                    depth_gt = ren.depth_only([mesh], [g.cam_T_obj], v.K)
                    self._gt[key] = (at_gt, symmetric_pixels(K, at_gt), depth_gt)
                at_gt, px_gt, depth_gt = self._gt[key]
                e_mssd.append(float(mssd(T, G, pts, syms, at_gt)[0][0]) / info.diameter)
                e_mspd.append(float(mspd(T, G, K, pts, syms, w, px_gt)[0]))
                e_vsd.append(
                    vsd(
                        d_est,
                        depth_gt,
                        depth_test,
                        v.K,
                        VSD_DELTA_TLESS,
                        VSD_TAUS,
                        info.diameter,
                    ).tolist()
                )
            rows.append(
                {
                    "im_id": v.im_id,
                    "obj_id": crops.obj_id,
                    "score": float(score),
                    "cam_T_obj": cam_T_obj.tolist(),
                    "time": float(t),
                    "gt_ids": [g.gt_id for g in gts],
                    "is_target": [
                        g.gt_id == crops.gt_id if targets is None else g.gt_id in targets
                        for g in gts
                    ],
                    "mssd": e_mssd,
                    "mspd": e_mspd,
                    "vsd": e_vsd,
                }
            )
        return rows
