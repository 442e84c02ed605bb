"""``episurf-viz eval``: BOP metrics on every multi-view group, the paper's table, diagnostics.

Every linked instance set of every view group (sets of 1 to V GT crops, the
paper's protocol) is estimated once with the multi-view method (sets of one
crop fall back to the single-view method, as in the paper) and, for the
single-view comparison, once per crop from that crop alone. Each estimate
gives one BOP result row per view (``cam_T_obj = cam_T_world @ world_T_obj``).
Variants: ``single_view``, ``multi_view`` (best hypothesis before refinement),
``multi_view_refined``.

Finished sets are appended to ``<out>.partial.jsonl`` (keyed by the run's
settings), so an interrupted run resumes where it stopped; sets run in
parallel worker processes.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shlex
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.allocator import keep_freed_memory
from core.bop import BopDataset
from core.config import EstimatorConfig, preset_config
from core.crops import CropSet, make_crop_set
from core.errors import DataError
from core.estimate import estimate_pose
from core.groups import LinkedInstance, dataset_groups, linked_instances
from core.metrics import mspd, mssd, vsd
from core.recall import VSD_DELTA_TLESS, VSD_TAUS, ImageObjectErrors, recalls
from core.results_csv import ResultRow, write_results
from core.symmetry import symmetric_point_distance, symmetry_transforms
from core.trace import Correspondences, Hypotheses, MaskSamples, MemoryTrace, Triplets

VARIANTS = ("single_view", "multi_view", "multi_view_refined")


@dataclass(frozen=True)
class EvalSettings:
    """What determines an evaluation's results (the resume key).

    ``config`` (the estimator's parameters as JSON) and ``model_digest`` (SHA-256 of the model
    file, ``oracle`` for the oracle) are filled in from the other fields when left empty, so a
    resume notices a changed estimator default or a model file replaced at the same path.
    """

    dataset: str
    split: str | None
    model: str
    views: int
    seed: int
    diagnostics: bool
    preset: str = "paper"
    config: str = ""
    model_digest: str = ""

    def __post_init__(self) -> None:
        if not self.config:
            cfg = preset_config(self.preset, seed=self.seed).to_dict()
            object.__setattr__(self, "config", json.dumps(cfg, sort_keys=True))
        if not self.model_digest:
            object.__setattr__(self, "model_digest", _model_digest(self.model))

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


class SetEvaluator:
    """Estimates and scores instance sets (one per worker process)."""

    def __init__(self, settings: EvalSettings):
        from episurf_viz.scene_run import load_model

        self.s = settings
        self.ds = BopDataset(settings.dataset, split=settings.split)
        self.model = load_model(settings.model, self.ds, seed=settings.seed)
        self.cfg = EstimatorConfig.from_dict(json.loads(settings.config))
        self._renderers: dict[tuple[int, int], Any] = {}

    def _renderer(self, w: int, h: int):
        from core.render_gl import GLRenderer

        if (w, h) not in self._renderers:
            self._renderers[(w, h)] = GLRenderer(w, h)
        return self._renderers[(w, h)]

    def run(self, inst: LinkedInstance) -> dict[str, Any]:
        """Rows, errors and diagnostics of one set (JSON-able)."""
        crops = make_crop_set(self.ds, inst)
        out: dict[str, Any] = {
            "set": set_id(inst),
            "scene_id": inst.scene_id,
            "group_id": inst.group_id,
            "gt_id": inst.gt_id,
            "obj_id": inst.obj_id,
            "im_ids": list(inst.im_ids),
        }
        trace = MemoryTrace(draws_wanted=0) if self.s.diagnostics and len(crops) > 1 else None
        t0 = time.perf_counter()
        run = estimate_pose(crops, self.model, self.ds, config=self.cfg, trace=trace)
        t_multi = time.perf_counter() - t0
        res = run.result
        out["multi_view"] = self._rows(crops, res.world_T_obj_unrefined, res.score, t_multi)
        out["multi_view_refined"] = self._rows(crops, res.world_T_obj, res.score, t_multi)
        out["time_multi_s"] = t_multi
        if len(crops) == 1:
            out["single_view"] = out["multi_view_refined"]
        else:
            out["single_view"] = []
            for v in crops.views:
                one = CropSet(
                    crops.scene_id,
                    crops.group_id,
                    crops.gt_id,
                    crops.obj_id,
                    [v],
                    crops.world_T_obj,
                )
                t0 = time.perf_counter()
                r1 = estimate_pose(one, self.model, self.ds, config=self.cfg).result
                out["single_view"] += self._rows(
                    one, r1.world_T_obj, r1.score, time.perf_counter() - t0
                )
        if trace is not None:
            out["diagnostics"] = stage_diagnostics(crops, trace, res, self.ds)
        return out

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
            depth_test = scene.depth(v.im_id)
            d_est = ren.depth_only([mesh], [cam_T_obj], v.K)
            for g in gts:
                G = torch.tensor(g.cam_T_obj)
                e_mssd.append(float(mssd(T, G, pts, syms)[0][0]) / info.diameter)
                e_mspd.append(float(mspd(T, G, torch.tensor(v.K), pts, syms, w)[0]))
                d_gt = ren.depth_only([mesh], [g.cam_T_obj], v.K)
                e_vsd.append(
                    vsd(
                        d_est, d_gt, depth_test, v.K, VSD_DELTA_TLESS, VSD_TAUS, info.diameter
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


def _work(inst: LinkedInstance) -> dict:
    return _WORKER.run(inst)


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


def _differences(old: dict[str, Any], new: dict[str, Any]) -> str:
    diffs = []
    for k, name in _SHOWN_SETTINGS.items():
        if old.get(k) != new.get(k):
            if k == "config":
                try:
                    a, b = json.loads(old.get(k) or "{}"), json.loads(new[k])
                    changed = sorted(f for f in set(a) | set(b) if a.get(f) != b.get(f))
                    diffs.append(f"{name} ({', '.join(changed[:4])})")
                except (TypeError, ValueError):
                    diffs.append(name)
            else:
                diffs.append(f"{name} {old.get(k)!r}, now {new.get(k)!r}")
    return "; ".join(diffs) or "unknown settings"


def _load_partial(
    path: Path, settings: EvalSettings, sets: list[LinkedInstance]
) -> tuple[dict[str, dict], bool]:
    """The finished sets of ``path`` (by set id) if it was written with ``settings``, and
    whether it holds any result of these settings. Every line is one finished set with the
    settings' key (and, to name what differs, the settings themselves).

    DataError (one line) if it holds results of other settings, of another layout of the
    sets (same set id, other object or views: the dataset changed) or is not a partial-results
    file at all. Lines cut by an interruption are skipped.
    """
    done: dict[str, dict] = {}
    same_run = False
    if not path.exists():
        return done, same_run
    if not path.is_file():
        raise DataError(f"{path} is not a file (it keeps the finished sets of an eval run)")
    key, mine = settings.key(), asdict(settings)
    by_id = {set_id(s): s for s in sets}
    advice = "pass --force to discard them and start over, or choose another --out"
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
            what = _differences(about, mine) if isinstance(about, dict) else "or an older version"
            raise DataError(f"{path} holds results of a run with other settings ({what}); {advice}")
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
    (resumed from the partial file) and the files it writes."""

    sets: list[LinkedInstance]
    done: dict[str, dict]
    out_csv: Path
    partial: Path
    resumes: bool

    def outputs(self) -> list[tuple[Path, str]]:
        """(path, option) of every results file the run writes."""
        return [(p, "--out") for p in variant_paths(self.out_csv).values()]


def plan_eval(
    settings: EvalSettings,
    scenes: list[int] | None,
    out_csv: Path,
    limit: int | None = None,
    force: bool = False,
) -> EvalPlan:
    """List the sets and check the partial file (see :func:`_load_partial`); ``force`` starts
    over (the partial file's results are ignored and the file is replaced)."""
    if limit is not None and limit < 1:
        raise DataError(f"--limit {limit}: expected at least 1 instance set")
    ds = BopDataset(settings.dataset, split=settings.split)
    sets = list_sets(ds, scenes, settings.views)
    if limit is not None:
        sets = sets[:limit]
    if not sets:
        raise DataError("nothing to evaluate: no visible instance in the chosen scenes")
    partial = partial_path(out_csv)
    done, same_run = ({}, False) if force else _load_partial(partial, settings, sets)
    return EvalPlan(sets, done, out_csv, partial, resumes=same_run)


def run_eval(
    settings: EvalSettings,
    scenes: list[int] | None,
    out_csv: Path,
    workers: int = 1,
    limit: int | None = None,
    progress=None,
    force: bool = False,
    threads: int = 1,
) -> dict[str, Any]:
    """Evaluate; returns the summary (also what ``--json`` writes). ``threads``: torch CPU
    threads per worker (the caller keeps workers x threads within the cores).

    Resumes from ``<out>.partial.jsonl`` if it was written with the same settings (DataError
    if with others, unless ``force``, which starts over)."""
    plan = plan_eval(settings, scenes, out_csv, limit=limit, force=force)
    sets, done, partial = plan.sets, plan.done, plan.partial
    key = settings.key()
    todo = [s for s in sets if set_id(s) not in done]
    if progress:
        progress(len(sets) - len(todo), len(sets))
    about = asdict(settings)
    with open(partial, "w" if force else "a") as f:

        def keep(result: dict) -> None:
            done[result["set"]] = result
            line = {"format": PARTIAL_FORMAT, "settings": key, "about": about, "result": result}
            f.write(json.dumps(line) + "\n")
            f.flush()
            if progress:
                progress(len([s for s in sets if set_id(s) in done]), len(sets))

        if workers <= 1 or len(todo) <= 1:
            _init_worker(settings, threads)
            for s in todo:
                keep(_work(s))
        else:
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_init_worker, initargs=(settings, threads)
            ) as pool:
                for fut in as_completed([pool.submit(_work, s) for s in todo]):
                    keep(fut.result())
    results = [done[set_id(s)] for s in sets]
    summary = summarize(results, settings)
    write_variant_csvs(results, out_csv)
    return summary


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

    Multi-view variants: one estimate per set (its MSSD is the same in every view);
    ``single_view``: one estimate per crop. Returns ``{"<views>": [share, count], ...,
    "all": [share, count]}``, views as the number of crops in the set.
    """
    by_views: dict[str, list[float]] = {}
    for r in results:
        rows = r[variant] if variant == "single_view" else r[variant][:1]
        errs = [row["mssd"][row["is_target"].index(True)] for row in rows]
        by_views.setdefault(str(len(r["im_ids"])), []).extend(errs)
        by_views.setdefault("all", []).extend(errs)
    return {
        k: [float(np.mean(np.array(e) < tol)), len(e)]
        for k, e in sorted(by_views.items(), key=lambda kv: (kv[0] == "all", kv[0]))
    }


def summarize(results: list[dict], settings: EvalSettings) -> dict[str, Any]:
    """Average recalls per variant and object, timings, diagnostics and the worst sets."""
    summary: dict[str, Any] = {"variants": {}, "per_object": {}, "settings": asdict(settings)}
    for variant in VARIANTS:
        rec = recalls(_items(results, variant))
        summary["variants"][variant] = {
            k: rec[k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "n")
        }
    for obj in sorted({r["obj_id"] for r in results}):
        sub = [r for r in results if r["obj_id"] == obj]
        summary["per_object"][str(obj)] = {v: recalls(_items(sub, v))["AR"] for v in VARIANTS}
    summary["within_10pct_mssd"] = {v: within_mssd(results, v) for v in VARIANTS}
    summary["sets"] = len(results)
    summary["mean_time_multi_view_s"] = float(np.mean([r["time_multi_s"] for r in results]))
    diags = [r["diagnostics"] for r in results if "diagnostics" in r]
    if diags:
        summary["diagnostics_mean"] = {k: float(np.mean([d[k] for d in diags])) for k in diags[0]}
    worst = sorted(
        results,
        key=lambda r: (
            -max(row["mssd"][row["is_target"].index(True)] for row in r["multi_view_refined"])
        ),
    )
    dataset_arg = (
        ""
        if settings.dataset == _default_dataset()
        else f" --dataset {shlex.quote(settings.dataset)}"
    )
    summary["worst"] = [
        {
            "set": r["set"],
            "obj_id": r["obj_id"],
            "views": len(r["im_ids"]),
            "mssd_rel": max(
                row["mssd"][row["is_target"].index(True)] for row in r["multi_view_refined"]
            ),
            "command": (
                f"episurf-viz scene {r['scene_id']:06d}{dataset_arg} --group {r['group_id']} "
                f"--instance {r['gt_id']} --seed {settings.seed} --model {settings.model}"
                + (f" --preset {settings.preset}" if settings.preset != "paper" else "")
            ),
        }
        for r in worst[:10]
    ]
    return summary


def _default_dataset() -> str:
    from episurf_viz.paths import sample_scenes_path

    return str(sample_scenes_path())


def write_variant_csvs(results: list[dict], out_csv: Path) -> list[Path]:
    """The refined multi-view rows to ``out_csv``; the other variants beside it."""
    paths = []
    for variant, path in variant_paths(out_csv).items():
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


def format_summary(summary: dict[str, Any]) -> str:
    """The paper-like table, per-object AR, timings, diagnostics and the worst sets."""
    names = {
        "single_view": "single-view (1 crop)",
        "multi_view": "multi-view hypotheses",
        "multi_view_refined": "+ multi-view refinement",
    }
    lines = [f"{'':<26}{'AR_VSD':>8}{'AR_MSSD':>9}{'AR_MSPD':>9}{'AR':>7}{'1-AR':>7}{'n':>6}"]
    for v, row in summary["variants"].items():
        lines.append(
            f"{names[v]:<26}{row['AR_VSD']:>8.3f}{row['AR_MSSD']:>9.3f}"
            f"{row['AR_MSPD']:>9.3f}{row['AR']:>7.3f}{1 - row['AR']:>7.3f}{row['n']:>6}"
        )
    lines.append(
        "AR per object (single / multi / refined): "
        + "; ".join(
            f"{o}: {a['single_view']:.2f}/{a['multi_view']:.2f}/{a['multi_view_refined']:.2f}"
            for o, a in summary["per_object"].items()
        )
    )
    if "within_10pct_mssd" in summary:
        lines.append("MSSD < 10 % of the diameter (share of target estimates, by crops per set):")
        for v, by in summary["within_10pct_mssd"].items():
            lines.append(
                f"  {names[v]:<24}"
                + "  ".join(f"{k} views {a:.3f} (n={n})" for k, (a, n) in by.items() if k != "all")
                + f"  all {by['all'][0]:.3f} (n={by['all'][1]})"
            )
    lines.append(
        f"{summary['sets']} sets; multi-view estimate "
        f"{summary['mean_time_multi_view_s']:.1f} s on average"
    )
    if "diagnostics_mean" in summary:
        lines.append(
            "stage diagnostics (mean over multi-view sets): "
            + ", ".join(f"{k} {v:.3f}" for k, v in summary["diagnostics_mean"].items())
        )
    lines.append("worst sets (open one in the debugger with its command):")
    for w in summary["worst"]:
        lines.append(
            f"  {w['set']} obj {w['obj_id']} ({w['views']} views): MSSD "
            f"{100 * w['mssd_rel']:.1f} % of diameter   {w['command']}"
        )
    return "\n".join(lines)

