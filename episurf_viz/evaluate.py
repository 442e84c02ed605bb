"""``episurf-viz eval``: BOP metrics on every multi-view group, the paper's table, diagnostics.

Every linked instance set of every view group (sets of 1 to V GT crops, the
paper's protocol) is estimated once with the multi-view method (sets of one
crop fall back to the single-view method, as in the paper) and, for the
single-view comparison, once per crop from that crop alone. Each estimate
gives one BOP result row per view (``cam_T_obj = cam_T_world @ world_T_obj``).
Variants: ``single_view``, ``multi_view`` (best hypothesis before refinement),
``multi_view_refined``.

Finished sets are appended to ``<out>.partial.jsonl`` (keyed by the run's settings and
code: :func:`code_fingerprint`), so an interrupted or failed run resumes where it stopped; a
run that completes removes it. Without ``--out`` nothing is kept. Sets run in parallel
worker processes or as Ray tasks.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing as mp
import os
import shlex
import signal
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.config import EstimatorConfig, canonical_preset, preset_config
from core.data.bop import BopDataset
from core.data.crops import CropSet, make_crop_set
from core.data.groups import LinkedInstance, ViewGroup, dataset_groups, linked_instances
from core.data.surface import KeysCache
from core.errors import DataError
from core.estimator.depth_refine import depth_refine
from core.estimator.estimate import estimate_pose
from core.estimator.multiview_refine import refine_over_views
from core.estimator.problem import Normalisers
from core.estimator.stages import timed
from core.kernels.allocator import keep_freed_memory
from core.metrics.pose_errors import mspd, mssd, symmetric_pixels, symmetric_points, vsd
from core.metrics.recall import VSD_DELTA_TLESS, VSD_TAUS, ImageObjectErrors, recalls
from core.metrics.results_csv import ResultRow, write_results
from core.metrics.symmetry import symmetric_point_distance, symmetry_transforms
from core.trace import Correspondences, Hypotheses, MaskSamples, MemoryTrace, Triplets

VARIANTS = (
    "single_view",
    "single_view_depth",
    "single_view_mv_refined",
    "single_view_depth_mv_refined",
    "multi_view",
    "multi_view_refined",
)
"""Every row of the table, in the paper's order (Table 1): SurfEmb single-view; + its depth
refinement; + the multi-view refinement of each (over the linked views); the multi-view
hypotheses (EpiSurfEmb); + multi-view refinement."""

SINGLE_VIEW_VARIANTS = VARIANTS[:4]
DEPTH_VARIANTS = ("single_view_depth", "single_view_depth_mv_refined")
VARIANT_NAMES = {
    "single_view": "SurfEmb single-view",
    "single_view_depth": "  + depth refinement",
    "single_view_mv_refined": "  + multi-view refinement",
    "single_view_depth_mv_refined": "  + depth + multi-view ref.",
    "multi_view": "multi-view hypotheses",
    "multi_view_refined": "  + multi-view refinement",
}


def parse_variants(text: str | None) -> tuple[str, ...]:
    """``--variants``: comma-separated names of :data:`VARIANTS` (any order; ``all``); returned
    in the table's order. DataError naming the unknown one."""
    if text is None or text.strip() == "all":
        return VARIANTS
    names = [t.strip().replace("-", "_") for t in text.split(",") if t.strip()]
    for n in names:
        if n not in VARIANTS:
            raise DataError(
                f"--variants: unknown variant {n!r}; expected some of "
                + ", ".join(v.replace("_", "-") for v in VARIANTS)
                + " (comma-separated) or all"
            )
    if not names:
        raise DataError("--variants: expected at least one variant name")
    return tuple(v for v in VARIANTS if v in names)


#: The packages whose versions change eval's numbers (part of :func:`code_fingerprint`).
NUMERIC_PACKAGES = (
    "torch",
    "numpy",
    "scipy",
    "numba",
    "llvmlite",
    "trimesh",
    "pyrender-maintained",
)

#: The source files of this package that shape eval's numbers besides ``core/``: this module
#: (rows, metrics' inputs, the summary) and the model loader.
EVAL_SOURCES = ("evaluate.py", "scene_run.py")


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> tuple[str, dict[str, Any]]:
    """What code computes an evaluation: ``(digest, about)``.

    ``about``: ``version`` (the package's), ``files`` (``{path: SHA-256, first 12 hex
    digits}`` of every ``.py`` file of ``core/``, sorted by relative path, ``__pycache__``
    left out, and of :data:`EVAL_SOURCES` in ``episurf_viz/``) and ``packages``
    (:data:`NUMERIC_PACKAGES`' installed versions). ``digest``: 16 hex digits of SHA-256 over
    all of it (the full file digests). Reading ~70 small files: a few milliseconds, once per
    process (the code a process runs is what it imported at its start)."""
    from importlib import metadata

    import core

    core_dir = Path(core.__file__).resolve().parent
    here = Path(__file__).resolve().parent
    paths = {
        f"core/{p.relative_to(core_dir).as_posix()}": p
        for p in core_dir.rglob("*.py")
        if "__pycache__" not in p.relative_to(core_dir).parts
    }
    paths.update({f"episurf_viz/{name}": here / name for name in EVAL_SOURCES})
    full = {rel: hashlib.sha256(paths[rel].read_bytes()).hexdigest() for rel in sorted(paths)}
    packages = {}
    for name in NUMERIC_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = "not installed"
    about = {
        "version": core.__version__,
        "files": {rel: d[:12] for rel, d in full.items()},
        "packages": packages,
    }
    blob = json.dumps({**about, "files": full}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16], about


@dataclass(frozen=True)
class EvalSettings:
    """What determines an evaluation's results (the resume key).

    ``config`` (the estimator's parameters as JSON), ``model_digest`` (SHA-256 of the model
    file, ``oracle`` for the oracle) and ``code`` (:func:`code_fingerprint`: the package
    version, the source of ``core/`` and of eval, the numeric packages' versions) are filled in
    when left empty, so a resume notices a changed estimator default, a model file replaced at
    the same path or a change of the code. ``variants``: the rows computed (:data:`VARIANTS`,
    the table's order).
    """

    dataset: str
    split: str | None
    model: str
    views: int
    seed: int
    diagnostics: bool
    preset: str = "reference"
    config: str = ""
    model_digest: str = ""
    variants: tuple[str, ...] = VARIANTS
    code: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "preset", canonical_preset(self.preset))
        if not self.config:
            cfg = preset_config(self.preset, seed=self.seed).to_dict()
            object.__setattr__(self, "config", json.dumps(cfg, sort_keys=True))
        if not self.model_digest:
            object.__setattr__(self, "model_digest", _model_digest(self.model))
        if not self.code:
            object.__setattr__(self, "code", code_fingerprint()[0])
        object.__setattr__(self, "variants", tuple(v for v in VARIANTS if v in self.variants))

    def key(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


def _model_digest(spec: str) -> str:
    """SHA-256 (first 16 hex digits) of a model file; the spec itself for ``oracle`` or a
    missing file (loading it reports that)."""
    path = Path(spec)
    if spec == "oracle" or not path.is_file():
        return spec
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise DataError(f"--model {spec}: cannot read the file ({e.strerror})") from None
    return h.hexdigest()[:16]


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


def set_id(inst: LinkedInstance) -> str:
    return f"{inst.scene_id:06d}-{inst.group_id}-{inst.gt_id}"


# --------------------------------------------------------------------------- one set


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

    def _renderer(self, w: int, h: int):
        from core.synth.render_gl import GLRenderer

        if (w, h) not in self._renderers:
            self._renderers[(w, h)] = GLRenderer(w, h)
        return self._renderers[(w, h)]

    def run(self, inst: LinkedInstance) -> dict[str, Any]:
        """Rows of every variant, errors, diagnostics and the profile of one set (JSON-able)."""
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
        if want & {"multi_view", "multi_view_refined"} or len(crops) == 1:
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
            self._single_view_rows(crops, want, out, prof, run if len(crops) == 1 else None)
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

    def _single_view_rows(self, crops: CropSet, want: set, out: dict, prof: Profile, run1) -> None:
        """The single-view rows: SurfEmb's estimate from each crop alone, its depth refinement
        and the multi-view refinement of both over the set's views (one row per crop each)."""
        rows: dict[str, list] = {v: [] for v in SINGLE_VIEW_VARIANTS}
        for v in crops.views:
            one = replace(crops, views=[v])
            if run1 is not None:  # a one-crop set: its multi-view estimate is the single-view one
                r1, t_sv = run1, out["time_multi_s"]
            else:
                t0 = time.perf_counter()
                r1 = self._estimate(one)
                t_sv = time.perf_counter() - t0
                prof.add_estimate("single_view estimate", r1.result.timings, t_sv)
            score = r1.result.score
            starts = {"single_view": (r1.result.world_T_obj, t_sv)}
            if want & set(DEPTH_VARIANTS):
                t0 = time.perf_counter()
                with prof("depth refinement"):
                    world = self._depth_refined(v, r1)
                starts["single_view_depth"] = (world, t_sv + time.perf_counter() - t0)
            for name, (world, t) in starts.items():
                if name in want:
                    with prof("metrics"):
                        rows[name] += self._rows(one, world, score, t)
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
                        rows[refined] += self._rows(one, world_r, score, t_r)
        for name, r in rows.items():
            if name in want:
                out[name] = r

    def _group_im_ids(self, crops: CropSet) -> tuple[int, ...]:
        """Every image of the view group of ``crops`` (the reference refines over them all)."""
        if self._groups is None:
            groups = dataset_groups(self.ds, n_views=self.s.views)
            self._groups = {(g.scene_id, g.group_id): g for g in groups}
        return self._groups[(crops.scene_id, crops.group_id)].im_ids

    def _depth_refined(self, v, r1) -> np.ndarray:
        """``world_T_obj`` of a single-view estimate after SurfEmb's depth refinement."""
        p = r1.problem
        cam_T_obj = v.cam_T_world @ r1.result.world_T_obj
        mesh = self.ds.mesh(p.obj_id)
        depth_render = self._renderer(p.r, p.r).depth_only([mesh], [cam_T_obj], v.K_crop)
        ref = depth_refine(
            cam_T_obj,
            p.mask_logits[0].cpu().numpy(),
            p.queries[0].reshape(p.r, p.r, -1).cpu().numpy(),
            v.K_crop,
            v.K,
            self._depth_image(v.scene_id, v.im_id),
            depth_render,
        )
        return v.world_T_cam @ ref.cam_T_obj

    def _depth_image(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W) sensor depth of an image of the current set, mm (read once per set)."""
        if im_id not in self._sensor_depth:
            self._sensor_depth[im_id] = self.ds.scene(scene_id).depth(im_id)
        return self._sensor_depth[im_id]

    def _rows(self, crops: CropSet, world_T_obj: np.ndarray, score: float, t: float) -> list:
        """One row per view, with its errors against every GT of the object in that image."""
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
                    "is_target": [g.gt_id == crops.gt_id for g in gts],
                    "mssd": e_mssd,
                    "mspd": e_mspd,
                    "vsd": e_vsd,
                }
            )
        return rows


def stage_diagnostics(crops: CropSet, trace: MemoryTrace, res, ds: BopDataset) -> dict:
    """Where errors come from: shares of good samples at each stage (5 % of the diameter)."""
    info = ds.object(crops.obj_id)
    tol = 0.05 * info.diameter
    syms = torch.tensor(symmetry_transforms(info))
    corr = trace.one(Correspondences)
    ms = trace.one(MaskSamples)
    r = crops.res
    coords = np.stack([v.obj_coords.reshape(r * r, 3) for v in crops.views])
    has = np.stack([v.mask_full.reshape(r * r) for v in crops.views])
    flat = ms.pix[:, 1] * r + ms.pix[:, 0]
    true_c = coords[ms.view, flat][corr.draw]  # (M, 3) true surface point of each u1
    ok = has[ms.view, flat][corr.draw]
    c_err = symmetric_point_distance(
        torch.tensor(corr.c[ok]).double(), torch.tensor(true_c[ok]).double(), syms
    ).numpy()
    W = crops.world_T_obj
    true_x = true_c @ W[:3, :3].T + W[:3, 3]
    x_err = np.linalg.norm(corr.x - true_x, axis=1)[ok & corr.valid]
    good_corr = corr.x_err < tol
    tri = trace.one(Triplets)
    hyp = trace.one(Hypotheses)
    order = np.argsort(hyp.pose_err, kind="stable")
    return {
        "c_good": float(np.mean(c_err < tol)),
        "x_good": float(np.mean(x_err < tol)),
        "corr_good": float(np.mean(good_corr[corr.valid])),
        "triplets_all_good": float(np.mean(good_corr[tri.idx].all(axis=1))),
        "winner_rank_by_error": int(np.nonzero(order == hyp.best)[0][0]),
        "best_hypothesis_err_rel": float(hyp.pose_err.min() / info.diameter),
        "mssd_rel_before_refine": res.errors_unrefined["mssd_mm"] / info.diameter,
        "mssd_rel_after_refine": res.errors["mssd_mm"] / info.diameter,
    }


_WORKER: SetEvaluator | None = None


def _init_worker(settings: EvalSettings, threads: int = 1) -> None:
    global _WORKER
    keep_freed_memory()
    torch.set_num_threads(threads)
    _WORKER = SetEvaluator(settings)


def _init_pool_worker(settings: EvalSettings, threads: int = 1) -> None:
    """A pool worker: Ctrl+C is the parent's to handle (it stops the pool); then
    :func:`_init_worker`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(settings, threads)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or "(no message)"
    return f"{type(e).__name__}: {text}"[:300]


def _work(inst: LinkedInstance) -> dict:
    """One set's result, or ``{"set": id, "failed": reason}`` after two tries (an exception
    in one set never ends the run)."""
    reason = ""
    for _ in range(2):
        try:
            return _WORKER.run(inst)
        except Exception as e:  # noqa: BLE001 (recorded with its reason, the run goes on)
            reason = _one_line(e)
    return {"set": set_id(inst), "failed": reason}


def _ray_work(settings: EvalSettings, threads: int, inst: LinkedInstance) -> dict:
    """A Ray task: one set, in a worker process that keeps its evaluator between tasks. A
    worker that runs other code than the driver (another checkout on a cluster machine) fails
    the set with that reason instead of computing other code's numbers."""
    mine = code_fingerprint()[0]
    if mine != settings.code:
        import socket

        return {
            "set": set_id(inst),
            "failed": f"the Ray worker on {socket.gethostname()} runs other code (fingerprint "
            f"{mine}, the driver's {settings.code}): install the same checkout everywhere",
        }
    if _WORKER is None or _WORKER.s != settings:
        _init_worker(settings, threads)
    return _work(inst)


# --------------------------------------------------------------------------- the run


PARTIAL_FORMAT = "episurf-viz-eval-partial"
_SHOWN_SETTINGS = {
    "dataset": "dataset",
    "split": "split",
    "model": "model",
    "model_digest": "model file contents",
    "views": "views",
    "seed": "seed",
    "diagnostics": "diagnostics",
    "config": "estimator parameters",
    "variants": "rows",
}


def partial_path(out_csv: Path) -> Path:
    """Where finished sets of a run writing ``out_csv`` are kept: ``<out>.partial.jsonl``."""
    return out_csv.with_name(out_csv.name + ".partial.jsonl")


def variant_paths(out_csv: Path) -> dict[str, Path]:
    """The results file of every variant: refined multi-view in ``out_csv``, the others beside."""
    return {
        v: out_csv
        if v == "multi_view_refined"
        else out_csv.with_name(f"{out_csv.stem}.{v.replace('_', '-')}{out_csv.suffix}")
        for v in VARIANTS
    }


def _about(settings: EvalSettings) -> dict[str, Any]:
    """The settings as a partial file's lines describe them: every field, and what the code
    fingerprint is made of (to name what differs when a resume is refused)."""
    return {**asdict(settings), "code_about": code_fingerprint()[1]}


def _code_differences(old: Any, new: dict[str, Any]) -> str:
    """What differs between two :func:`code_fingerprint` descriptions, in a few words."""
    if not isinstance(old, dict):
        return "not recorded: written by an older episurf-viz"
    parts = []
    if old.get("version") != new["version"]:
        parts.append(f"version {old.get('version')}, now {new['version']}")
    of, nf = old.get("files") or {}, new["files"]
    changed = sorted(f for f in set(of) | set(nf) if of.get(f) != nf.get(f))
    if changed:
        how = {
            f: "added" if f not in of else "removed" if f not in nf else "changed" for f in changed
        }
        shown = ", ".join(f"{f} {how[f]}" for f in changed[:3])
        parts.append(shown + (f" and {len(changed) - 3} more files" if len(changed) > 3 else ""))
    op, npk = old.get("packages") or {}, new["packages"]
    for name in sorted(set(op) | set(npk)):
        if op.get(name) != npk.get(name):
            parts.append(f"{name} {op.get(name)}, now {npk.get(name)}")
    return "; ".join(parts) or "another code fingerprint"


def _differences(old: dict[str, Any], new: dict[str, Any]) -> tuple[str, str]:
    """``(kind, what)``: ``kind`` is ``code``, ``settings`` or ``settings and code``; ``what``
    names each difference."""
    diffs = []
    for k, name in _SHOWN_SETTINGS.items():
        if old.get(k) != new.get(k) and not (k == "variants" and k not in old):
            if k == "config":
                try:
                    a, b = json.loads(old.get(k) or "{}"), json.loads(new[k])
                    changed = sorted(f for f in set(a) | set(b) if a.get(f) != b.get(f))
                    diffs.append(f"{name} ({', '.join(changed[:4])})")
                except (TypeError, ValueError):
                    diffs.append(name)
            elif k == "variants":
                diffs.append(f"{name} {','.join(old[k] or [])}, now {','.join(new[k])}")
            else:
                diffs.append(f"{name} {old.get(k)!r}, now {new.get(k)!r}")
    code = old.get("code") != new.get("code")
    if code:
        diffs.append("code: " + _code_differences(old.get("code_about"), new["code_about"]))
    if not diffs:
        return "settings", "unknown settings"
    kind = "settings and code" if code and len(diffs) > 1 else "code" if code else "settings"
    return kind, "; ".join(diffs)


def _load_partial(
    path: Path, settings: EvalSettings, sets: list[LinkedInstance], advice: str
) -> tuple[dict[str, dict], bool]:
    """The finished sets of ``path`` (by set id) if it was written with ``settings`` and the
    same code, and whether it holds any result. Every line is one finished set with the
    settings' key (and, to name what differs, the settings and the code's description).

    DataError (one line, ending with ``advice``) if it holds results of other settings or
    other code, of another layout of the sets (same set id, other object or views: the
    dataset changed) or is not a partial-results file at all. Lines cut by an interruption
    are skipped.
    """
    done: dict[str, dict] = {}
    same_run = False
    if not path.exists():
        return done, same_run
    if not path.is_file():
        raise DataError(f"{path} is not a file (it keeps the finished sets of an eval run)")
    key, mine = settings.key(), json.loads(json.dumps(_about(settings)))  # as read back
    by_id = {set_id(s): s for s in sets}
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: unreadable partial results ({e}); {advice}") from None
    for n, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interruption
        if not isinstance(rec, dict):
            raise DataError(f"{path} line {n}: not an eval partial-results line; {advice}")
        if rec.get("settings") != key or not isinstance(rec.get("result"), dict):
            about = rec.get("about") if rec.get("format") == PARTIAL_FORMAT else None
            if isinstance(about, dict):
                kind, what = _differences(about, mine)
            else:
                kind, what = "settings", "or an older version"
            raise DataError(f"{path} holds results of a run with other {kind} ({what}); {advice}")
        result = rec["result"]
        inst = by_id.get(result.get("set"))
        if inst is not None and (
            result.get("obj_id") != inst.obj_id or result.get("im_ids") != list(inst.im_ids)
        ):
            raise DataError(
                f"{path}: set {result.get('set')} was object {result.get('obj_id')} in images "
                f"{result.get('im_ids')}, now object {inst.obj_id} in {list(inst.im_ids)} "
                f"(the dataset changed); {advice}"
            )
        done[result["set"]] = result
        same_run = True
    return done, same_run


@dataclass
class EvalPlan:
    """What a run will do, checked before any estimate: the sets, those already finished
    (resumed from the partial file) and the files it writes.

    ``out_csv`` None: no results files and no partial file (the table is only printed).
    ``fresh``: the partial file is discarded when the run starts (``--fresh`` / ``--force``).
    ``resumes``: the partial file holds sets of these settings and this code (it is this
    run's own, so its results files may be replaced); ``resumed``: how many of ``sets``.
    """

    sets: list[LinkedInstance]
    done: dict[str, dict]
    out_csv: Path | None
    partial: Path | None
    resumes: bool
    variants: tuple[str, ...] = VARIANTS
    fresh: bool = False

    @property
    def resumed(self) -> int:
        return sum(set_id(s) in self.done for s in self.sets)

    def outputs(self) -> list[tuple[Path, str]]:
        """(path, option) of every results file the run writes."""
        if self.out_csv is None:
            return []
        paths = variant_paths(self.out_csv)
        return [(paths[v], "--out") for v in VARIANTS if v in self.variants]

    def start_line(self) -> str | None:
        """The line that says, before any work, where the run's sets come from: resumed from
        the partial file, or the partial file discarded; None when neither."""
        if self.partial is None:
            return None
        if self.resumes:
            return (
                f"resuming: {self.resumed} of {len(self.sets)} sets from {self.partial} (the "
                f"same settings and code), {len(self.sets) - self.resumed} to compute; --fresh "
                "starts over"
            )
        if self.fresh and self.partial.exists():
            return f"starting over: {self.partial} (an earlier run's finished sets) is discarded"
        return None


def plan_eval(
    settings: EvalSettings,
    scenes: list[int] | None,
    out_csv: Path | None,
    limit: int | None = None,
    fresh: bool = False,
) -> EvalPlan:
    """List the sets and check the partial file (see :func:`_load_partial`); ``fresh`` starts
    over (the partial file's results are ignored and the file removed when the run starts).
    ``out_csv`` None: nothing is written and nothing resumed."""
    if limit is not None and limit < 1:
        raise DataError(f"--limit {limit}: expected at least 1 instance set")
    ds = BopDataset(settings.dataset, split=settings.split)
    sets = list_sets(ds, scenes, settings.views)
    if limit is not None:
        sets = sets[:limit]
    if not sets:
        raise DataError("nothing to evaluate: no visible instance in the chosen scenes")
    if out_csv is None:
        return EvalPlan(sets, {}, None, None, resumes=False, variants=settings.variants)
    partial = partial_path(out_csv)
    plan = EvalPlan(sets, {}, out_csv, partial, False, variants=settings.variants, fresh=fresh)
    if not fresh:
        existing = [p for p, _ in plan.outputs() if p.exists()]
        advice = (
            f"pass --force to discard them and replace {existing[0]}, or choose another --out"
            if existing
            else "pass --fresh to discard them and start over, or choose another --out"
        )
        plan.done, plan.resumes = _load_partial(partial, settings, sets, advice)
    return plan


def run_eval(
    settings: EvalSettings,
    plan: EvalPlan,
    workers: int = 1,
    progress=None,
    threads: int = 1,
    ray: str | None = None,
) -> tuple[dict[str, Any], list[dict]]:
    """Evaluate the sets of ``plan`` (:func:`plan_eval`); returns the summary (also what
    ``--json`` writes) and every finished set's record (what ``--records`` writes, one per
    set in the plan's order, failed ones left out). ``threads``: torch CPU threads per worker
    (the caller keeps workers x threads within the cores).

    Backends: one process (``workers`` 1), a local process pool (``workers`` > 1, at most one
    per set to compute), or Ray tasks (``ray``: ``"local"`` starts a local Ray instance with
    ``workers x threads`` CPUs, any other value is the address of a running cluster, e.g.
    ``"auto"`` or ``"10.0.0.1:6379"``). A set that raises is tried twice, a set whose worker
    dies is retried once; after that it is recorded in ``summary["failed"]`` (set, reason,
    the command that reproduces it) and the run goes on. ``progress(done, total, failed)``
    after every set.

    Sets of ``plan.done`` are not computed again (``summary["sets_resumed"]`` counts them).
    Every finished set is appended to ``plan.partial`` (created at the first one; removed
    first when ``plan.fresh``); failed sets are not kept there, so a resumed run tries them
    again. The results files are written at the end (``summary["results_files"]``); the
    partial file stays: :func:`finish_partial` removes it once the caller has written
    everything else."""
    sets, done, partial = plan.sets, dict(plan.done), plan.partial
    key = settings.key()
    todo = [s for s in sets if set_id(s) not in done]
    resumed = len(sets) - len(todo)
    by_id = {set_id(s): s for s in sets}
    failed: dict[str, dict] = {}

    def report() -> None:
        if progress:
            progress(len([s for s in sets if set_id(s) in done]), len(sets), len(failed))

    report()
    about = _about(settings)
    if partial is not None and plan.fresh:
        partial.unlink(missing_ok=True)
    handle: list = []  # the partial file, opened at the first finished set

    def fail(sid: str, reason: str) -> None:
        failed[sid] = {
            "set": sid,
            "reason": reason,
            "command": scene_command(by_id[sid], settings),
        }
        report()

    def keep(result: dict) -> None:
        if "failed" in result:
            fail(result["set"], result["failed"])
            return
        done[result["set"]] = result
        if partial is not None:
            if not handle:
                handle.append(open(partial, "a"))  # noqa: SIM115 (closed below)
            line = {"format": PARTIAL_FORMAT, "settings": key, "about": about, "result": result}
            handle[0].write(json.dumps(line) + "\n")
            handle[0].flush()
        report()

    try:
        if ray is not None:
            _run_ray(todo, settings, workers, threads, ray, keep, fail)
        elif workers <= 1 or len(todo) <= 1:
            _init_worker(settings, threads)
            for s in todo:
                keep(_work(s))
        else:
            _run_pool(todo, settings, min(workers, len(todo)), threads, keep, fail)
    finally:
        if handle:
            handle[0].close()
    results = [done[set_id(s)] for s in sets if set_id(s) in done]
    failures = [failed[set_id(s)] for s in sets if set_id(s) in failed]
    if not results:
        first = failures[0]
        raise DataError(
            f"every one of the {len(sets)} sets failed; set {first['set']}: {first['reason']} "
            f"(reproduce: {first['command']})"
        )
    summary = summarize(results, settings)
    summary["failed"] = failures
    summary["sets_resumed"] = resumed
    paths = []
    if plan.out_csv is not None:
        paths = write_variant_csvs(results, plan.out_csv, settings.variants)
    summary["results_files"] = [str(p) for p in paths]
    return summary, results


def finish_partial(plan: EvalPlan, summary: dict[str, Any]) -> str | None:
    """After a run and every file it writes: remove the partial file if every set finished
    (the run is complete), keep it if some failed. Returns the line that says it is kept
    (None otherwise)."""
    if plan.partial is None or not plan.partial.exists():
        return None
    if summary["failed"]:
        return (
            f"kept {plan.partial}: {len(summary['failed'])} set(s) failed; the same command "
            "resumes and tries them again (--fresh starts over)"
        )
    plan.partial.unlink()
    return None


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Ctrl+C or SIGTERM during a pool run: end the workers now (not after their sets) and
    drop the queued sets. ``_processes`` is the executor's own table of its workers."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


def _run_pool(todo, settings, workers, threads, keep, fail) -> None:
    """Sets on a process pool. If a worker dies (the pool breaks), the sets it left unfinished
    are run again, each in a pool of its own, so the one that kills its worker twice is
    recorded as failed and no other set is lost."""
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")

    def pool_of(n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            n, mp_context=ctx, initializer=_init_pool_worker, initargs=(settings, threads)
        )

    broken = []
    with pool_of(workers) as pool:
        try:
            futures = {pool.submit(_work, s): s for s in todo}
            for fut in as_completed(futures):
                try:
                    keep(fut.result())
                except BrokenProcessPool:
                    broken.append(futures[fut])
        except BaseException:
            _stop_pool(pool)
            raise
    for s in broken:
        with pool_of(1) as pool:
            try:
                keep(pool.submit(_work, s).result())
            except BrokenProcessPool:
                fail(set_id(s), "its worker process died twice (killed, or out of memory)")
            except BaseException:
                _stop_pool(pool)
                raise


def _run_ray(todo, settings, workers, threads, address, keep, fail) -> None:
    """Sets as Ray tasks (see :func:`run_eval`); a task whose worker dies is retried once."""
    try:
        import ray
    except ImportError:
        raise DataError("--ray needs Ray, an optional extra: pip install -e '.[cluster]'") from None
    started = not ray.is_initialized()
    if started:
        opts: dict[str, Any] = dict(
            include_dashboard=False, log_to_driver=False, logging_level="ERROR"
        )
        try:
            if address == "local":
                ray.init(num_cpus=workers * threads, **opts)
            else:
                ray.init(address=address, **opts)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = "a local Ray instance" if address == "local" else f"Ray at {address}"
            raise DataError(f"--ray: cannot start or reach {where} ({_one_line(e)})") from None
    try:
        task = ray.remote(max_retries=1, num_cpus=threads)(_ray_work)
        refs = {task.remote(settings, threads, s): s for s in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    keep(ray.get(ref))
                except ray.exceptions.RayError as e:
                    fail(set_id(refs[ref]), _one_line(e).split("\n")[0])
    finally:
        if started:
            ray.shutdown()


def _items(results: list[dict], variant: str) -> list[ImageObjectErrors]:
    by_key: dict[tuple[int, int, int], list[dict]] = {}
    for r in results:
        for row in r[variant]:
            by_key.setdefault((r["scene_id"], row["im_id"], row["obj_id"]), []).append(row)
    items = []
    for k, rows in by_key.items():
        gt_ids = rows[0]["gt_ids"]
        items.append(
            ImageObjectErrors(
                key=k,
                scores=np.array([x["score"] for x in rows]),
                gt_ids=np.array(gt_ids),
                is_target=np.any([x["is_target"] for x in rows], axis=0),
                mssd=np.array([x["mssd"] for x in rows]),
                mspd=np.array([x["mspd"] for x in rows]),
                vsd=np.array([x["vsd"] for x in rows]),
            )
        )
    return items


def within_mssd(results: list[dict], variant: str, tol: float = 0.1) -> dict[str, list]:
    """Share of target estimates with MSSD below ``tol`` of the diameter, by set size.

    Multi-view variants: one estimate per set (its MSSD is the same in every view); the
    single-view variants: one estimate per crop. Returns ``{"<views>": [share, count], ...,
    "all": [share, count]}``, views as the number of crops in the set.
    """
    by_views: dict[str, list[float]] = {}
    for r in results:
        rows = r[variant] if variant in SINGLE_VIEW_VARIANTS else r[variant][:1]
        errs = [row["mssd"][row["is_target"].index(True)] for row in rows]
        by_views.setdefault(str(len(r["im_ids"])), []).extend(errs)
        by_views.setdefault("all", []).extend(errs)
    return {
        k: [float(np.mean(np.array(e) < tol)), len(e)]
        for k, e in sorted(by_views.items(), key=lambda kv: (kv[0] == "all", kv[0]))
    }


def scene_command(inst, settings: EvalSettings) -> str:
    """The ``episurf-viz scene`` command that opens a set (a result dict or a
    :class:`LinkedInstance`) in the debugger with this run's settings."""
    get = inst.get if isinstance(inst, dict) else lambda k: getattr(inst, k)
    dataset_arg = (
        ""
        if settings.dataset == _default_dataset()
        else f" --dataset {shlex.quote(settings.dataset)}"
    )
    return (
        f"episurf-viz scene {get('scene_id'):06d}{dataset_arg} --group {get('group_id')} "
        f"--instance {get('gt_id')} --seed {settings.seed} --model {settings.model}"
        + (f" --preset {settings.preset}" if settings.preset != "reference" else "")
    )


def summarize(results: list[dict], settings: EvalSettings) -> dict[str, Any]:
    """Average recalls per variant and object, error reductions, timings, the profile,
    diagnostics and the worst sets.

    ``variants[v]``: AR, AR_VSD, AR_MSSD, AR_MSPD, n, views (crops per estimate: 1 for
    single-view rows, the largest set for the others), ``error_reduction``: 1 - (1 - AR) /
    (1 - AR of the best single-view row), as the paper compares (None without a single-view
    row or when that row is perfect).
    """
    variants = [v for v in settings.variants if all(v in r for r in results)]
    summary: dict[str, Any] = {
        "preset": settings.preset,
        "config": json.loads(settings.config),
        "variants": {},
        "per_object": {},
        "settings": asdict(settings),
    }
    views = max(len(r["im_ids"]) for r in results)
    for variant in variants:
        rec = recalls(_items(results, variant))
        summary["variants"][variant] = {
            k: rec[k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "n")
        }
        summary["variants"][variant]["views"] = (
            1 if variant in ("single_view", "single_view_depth") else views
        )
    single = [summary["variants"][v]["AR"] for v in variants if v in SINGLE_VIEW_VARIANTS[:2]]
    best = max(single) if single else None
    for row in summary["variants"].values():
        row["error_reduction"] = (
            None if best is None or best >= 1.0 else float(1 - (1 - row["AR"]) / (1 - best))
        )
    for obj in sorted({r["obj_id"] for r in results}):
        sub = [r for r in results if r["obj_id"] == obj]
        summary["per_object"][str(obj)] = {v: recalls(_items(sub, v))["AR"] for v in variants}
    summary["within_10pct_mssd"] = {v: within_mssd(results, v) for v in variants}
    summary["sets"] = len(results)
    multi = [r["time_multi_s"] for r in results if "time_multi_s" in r]
    if multi:
        summary["mean_time_multi_view_s"] = float(np.mean(multi))
    profiles = [r["profile"] for r in results if "profile" in r]
    if profiles:
        parts = sorted({k for p in profiles for k in p})
        summary["profile_mean_s"] = {
            k: float(np.sum([p.get(k, 0.0) for p in profiles]) / len(profiles)) for k in parts
        }
        summary["mean_time_per_set_s"] = float(np.mean([sum(p.values()) for p in profiles]))
    diags = [r["diagnostics"] for r in results if "diagnostics" in r]
    if diags:
        summary["diagnostics_mean"] = {k: float(np.mean([d[k] for d in diags])) for k in diags[0]}
    ranked = "multi_view_refined" if "multi_view_refined" in variants else variants[-1]
    worst = sorted(
        results,
        key=lambda r: -max(row["mssd"][row["is_target"].index(True)] for row in r[ranked]),
    )
    summary["worst_by"] = ranked
    summary["worst"] = [
        {
            "set": r["set"],
            "obj_id": r["obj_id"],
            "views": len(r["im_ids"]),
            "mssd_rel": max(row["mssd"][row["is_target"].index(True)] for row in r[ranked]),
            "command": scene_command(r, settings),
        }
        for r in worst[:10]
    ]
    return summary


def _default_dataset() -> str:
    from episurf_viz.paths import sample_scenes_path

    return str(sample_scenes_path())


def write_variant_csvs(
    results: list[dict], out_csv: Path, variants: tuple[str, ...] = VARIANTS
) -> list[Path]:
    """The refined multi-view rows to ``out_csv``; the other variants beside it."""
    paths = []
    for variant, path in variant_paths(out_csv).items():
        if variant not in variants:
            continue
        rows = [
            ResultRow(
                r["scene_id"],
                row["im_id"],
                row["obj_id"],
                row["score"],
                np.array(row["cam_T_obj"]),
                row["time"],
            )
            for r in results
            for row in r[variant]
        ]
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
        try:  # a complete file or the old one, never half of one
            write_results(tmp, rows)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        paths.append(path)
    return paths


def format_summary(summary: dict[str, Any], profile: bool = False) -> str:
    """The paper-like table (Table 1's layout), per-object AR, timings, diagnostics, failed
    and worst sets; ``profile``: also the seconds per part of a set."""
    names = VARIANT_NAMES
    lines = [
        f"{'':<30}{'views':>6}{'AR':>7}{'1-AR':>7}{'AR_VSD':>8}{'AR_MSSD':>9}{'AR_MSPD':>9}"
        f"{'n':>6}{'err. red.':>11}"
    ]
    for v, row in summary["variants"].items():
        red = row.get("error_reduction")
        lines.append(
            f"{names[v]:<30}{row.get('views', ''):>6}{row['AR']:>7.3f}{1 - row['AR']:>7.3f}"
            f"{row['AR_VSD']:>8.3f}{row['AR_MSSD']:>9.3f}{row['AR_MSPD']:>9.3f}{row['n']:>6}"
            + (f"{100 * red:>10.0f}%" if red is not None else f"{'-':>11}")
        )
    lines.append("(err. red.: 1 - (1-AR) / (1-AR) of the best single-view row, as in the paper)")
    shown = list(summary["variants"])
    short = {v: v.replace("single_view", "sv").replace("multi_view", "mv") for v in shown}
    lines.append("AR per object: " + " / ".join(short[v] for v in shown))
    for o, a in summary["per_object"].items():
        lines.append(f"  object {o:>3}: " + " / ".join(f"{a[v]:.2f}" for v in shown))
    if "within_10pct_mssd" in summary:
        lines.append("MSSD < 10 % of the diameter (share of target estimates, by crops per set):")
        for v, by in summary["within_10pct_mssd"].items():
            lines.append(
                f"  {names[v].strip():<28}"
                + "  ".join(f"{k} views {a:.3f} (n={n})" for k, (a, n) in by.items() if k != "all")
                + f"  all {by['all'][0]:.3f} (n={by['all'][1]})"
            )
    timing = f"{summary['sets']} sets"
    if "mean_time_multi_view_s" in summary:
        timing += f"; multi-view estimate {summary['mean_time_multi_view_s']:.1f} s on average"
    if "mean_time_per_set_s" in summary:
        timing += f"; {summary['mean_time_per_set_s']:.1f} s per set in all"
    lines.append(timing)
    if profile and "profile_mean_s" in summary:
        prof = summary["profile_mean_s"]
        total = sum(prof.values()) or 1.0
        lines.append("seconds per set, by part (mean over sets; --profile):")
        for part, t in sorted(prof.items(), key=lambda kv: -kv[1]):
            lines.append(f"  {part:<44}{t:>8.2f} s {100 * t / total:>5.1f} %")
    if "diagnostics_mean" in summary:
        lines.append(
            "stage diagnostics (mean over multi-view sets): "
            + ", ".join(f"{k} {v:.3f}" for k, v in summary["diagnostics_mean"].items())
        )
    if summary.get("failed"):
        lines.append(f"FAILED sets ({len(summary['failed'])}; the others are in the table):")
        for f in summary["failed"]:
            lines.append(f"  {f['set']}: {f['reason']}   reproduce: {f['command']}")
    by = names.get(summary.get("worst_by", "multi_view_refined"), "").strip()
    lines.append(f"worst sets by {by} (open one in the debugger with its command):")
    for w in summary["worst"]:
        lines.append(
            f"  {w['set']} obj {w['obj_id']} ({w['views']} views): MSSD "
            f"{100 * w['mssd_rel']:.1f} % of diameter   {w['command']}"
        )
    return "\n".join(lines)
