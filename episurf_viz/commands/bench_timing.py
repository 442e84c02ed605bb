"""``episurf-viz bench``: per-stage timings of the estimator (reported, never asserted).

Runs the estimator on sample scene 000001 (first 4-view group, first instance seen in >= 2
views) at a preset's parameters (``reference`` by default) with the oracle model and the null
trace, several times, and reports the median time of every stage, the peak resident memory,
the overhead of a full in-memory trace, whether the pose is the same on 1 thread, the wall time
of ``scene 000001 --no-serve --save`` and its parts (:mod:`episurf_viz.commands.bench_scene`), and
how the time grows with the number of mask samples, views and surface samples.
"""

from __future__ import annotations

import json
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from core.config import EstimatorConfig, canonical_preset, preset_config
from core.data.bop import BopDataset
from core.data.crops import CropSet, gt_crop_set
from core.errors import DataError
from core.estimator.estimate import estimate_pose
from core.models.oracle import OracleModel
from core.trace import MemoryTrace, NullTrace
from episurf_viz.run.paths import sample_scenes_path


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _time_runs(
    crops: CropSet,
    model,
    dataset: BopDataset,
    config: EstimatorConfig,
    repeats: int,
    device: str,
    trace_factory: Callable = NullTrace,
) -> dict[str, float]:
    """Median seconds per stage (and ``total_s`` without the model forward) over runs."""
    per_stage: dict[str, list[float]] = {}
    totals = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run = estimate_pose(
            crops, model, dataset, config=config, trace=trace_factory(), device=device
        )
        wall = time.perf_counter() - t0
        for k, v in run.result.timings.items():
            per_stage.setdefault(k, []).append(v)
        totals.append(wall - run.result.timings.get("model", 0.0))
    out = {k: statistics.median(v) for k, v in per_stage.items()}
    out["total_s"] = statistics.median(totals)
    return out


def viewer_latency(
    dataset: Path | None, device: str, n: int = 20, repeats: int = 3
) -> dict[str, float]:
    """Latency of stepping a draw and of a live probe in the viser debugger (server side), and
    ``rerun_s``: the debugger's Re-run with another seed (the model's outputs and keys reused;
    the median of ``repeats``, seeds +1, +2, ...) beside ``estimate_s``, the command's own
    run (dataset, model and crops included; wall seconds)."""
    from episurf_viz.rerun import free_port
    from episurf_viz.run.actions import RerunRequest, scene_actions
    from episurf_viz.run.request import SceneRequest
    from episurf_viz.run.scene_run import RunCache, run_scene
    from episurf_viz.viser import ViserDebugger

    cache = RunCache()
    t0 = time.perf_counter()
    request = SceneRequest(1, dataset=dataset, device=device)
    sr = run_scene(request, command="episurf-viz bench", cache=cache)
    estimate_s = time.perf_counter() - t0
    dbg = ViserDebugger(sr, port=free_port())  # a throwaway server
    try:
        out = dbg.time_step(n)
    finally:
        dbg.stop()
    rerun = scene_actions(sr, cache).rerun
    times = []
    for k in range(1, repeats + 1):
        req = RerunRequest(1, sr.group.group_id, None, sr.config.seed + k, sr.config.n_mask_samples)
        t0 = time.perf_counter()
        rerun(req, lambda _stage: None)
        times.append(time.perf_counter() - t0)
    return {**out, "rerun_s": statistics.median(times), "estimate_s": estimate_s}


def thread_independence(
    crops: CropSet, model, dataset: BopDataset, config: EstimatorConfig, device: str
) -> dict[str, Any]:
    """One estimate on 1 thread and one on the current count (2 if that is 1): whether the
    pose and the score are the same bit for bit, and the largest pose entry difference."""
    n = torch.get_num_threads()
    counts = (1, n if n > 1 else 2)
    results = []
    for t in counts:
        torch.set_num_threads(t)
        try:
            results.append(
                estimate_pose(crops, model, dataset, config=config, device=device).result
            )
        finally:
            torch.set_num_threads(n)
    a, b = results
    diff = float(abs(a.world_T_obj - b.world_T_obj).max())
    return {"threads": list(counts), "same": diff == 0 and a.score == b.score, "max_diff": diff}


def _busy_processes(n: int) -> list:
    """n processes that keep one core each busy (a pure-Python spin loop) until killed."""
    import subprocess
    import sys

    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _under_load(
    crops: CropSet,
    model,
    dataset: BopDataset,
    config: EstimatorConfig,
    repeats: int,
    device: str,
    threads: int | str,
    load: int,
) -> dict[str, Any]:
    """The estimate timed beside ``load`` busy processes of the benchmark's own (threads chosen
    again for them, and once more after they end): ``{"processes", "threads", "stages",
    "total_s"}``."""
    from episurf_viz.run.threads import apply_threads

    busy = _busy_processes(load)
    try:
        time.sleep(0.5)  # let them start
        loaded_line = apply_threads(threads)
        loaded = _time_runs(crops, model, dataset, config, repeats, device)
    finally:
        for b in busy:
            b.kill()
            b.wait()
        apply_threads(threads)
    return {
        "processes": load,
        "threads": loaded_line,
        "stages": {k: v for k, v in loaded.items() if k != "total_s"},
        "total_s": loaded["total_s"],
    }


def _scaling(
    crops: CropSet,
    model,
    dataset: BopDataset,
    config: EstimatorConfig,
    device: str,
    say: Callable[[str], None],
) -> dict[str, dict[str, float]]:
    """Total seconds (one run each) as the mask samples, the views and the surface samples
    grow: ``{"n_mask_samples": {n: s}, "views": {v: s}, "n_surface": {n: s}}``."""
    grow: dict[str, dict[str, float]] = {"n_mask_samples": {}, "views": {}, "n_surface": {}}
    for n in (1000, 2500, 5000, 10000):
        say(f"scaling: {n} mask samples")
        grow["n_mask_samples"][str(n)] = _time_runs(
            crops, model, dataset, replace(config, n_mask_samples=n), 1, device
        )["total_s"]
    for v in range(2, len(crops) + 1):
        say(f"scaling: {v} views")
        sub = replace(crops, views=crops.views[:v])
        grow["views"][str(v)] = _time_runs(sub, model, dataset, config, 1, device)["total_s"]
    for n in (10_000, 20_000, 40_000, 70_000):
        say(f"scaling: {n} surface samples")
        grow["n_surface"][str(n)] = _time_runs(
            crops, model, dataset, replace(config, n_surface=n), 1, device
        )["total_s"]
    return grow


def _stage_report(
    crops: CropSet,
    model,
    dataset: BopDataset,
    config: EstimatorConfig,
    preset: str,
    repeats: int,
    device: str,
    thread_line: str,
) -> dict[str, Any]:
    """The quiet runs: a warm-up estimate, the median stage times with the null trace and the
    total with a full in-memory trace, the peak RSS and the parameters."""
    estimate_pose(crops, model, dataset, config=replace(config, n_mask_samples=500), device=device)
    stages = _time_runs(crops, model, dataset, config, repeats, device)
    total = stages.pop("total_s")
    traced = _time_runs(
        crops,
        model,
        dataset,
        config,
        max(1, repeats // 2),
        device,
        trace_factory=lambda: MemoryTrace(draws_wanted=8),
    )
    return {
        "stages": stages,
        "total_s": total,
        "threads": thread_line,
        "total_with_memory_trace_s": traced["total_s"],
        "peak_rss_mb": _peak_rss_mb(),
        "params": {
            "preset": preset,
            **config.to_dict(),
            "views": len(crops),
            "res": crops.res,
            "device": device,
            "threads": torch.get_num_threads(),
        },
    }


def run_bench(
    dataset: Path | None = None,
    preset: str = "reference",
    threads: int | str = "auto",
    load: int = 0,
    repeats: int = 3,
    device: str = "cpu",
    scaling: bool = True,
    viewer: bool = True,
    scene: bool = True,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Benchmark the estimator at a preset's parameters; returns the JSON-able report.

    ``threads``: torch CPU threads or ``auto`` (:func:`episurf_viz.run.threads.choose_threads`,
    chosen again under load). ``load`` > 0: the estimate is timed again beside that many busy
    processes of the benchmark's own; the report adds ``loaded_total_s`` and ``load_ratio``
    (loaded / quiet total).
    """
    from episurf_viz.run.threads import apply_threads

    thread_line = apply_threads(threads)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise DataError(f"repeats must be a whole number of at least 1, got {repeats!r}")
    bop_dataset = BopDataset(dataset or sample_scenes_path())
    preset = canonical_preset(preset)
    config = preset_config(preset)
    crops = gt_crop_set(bop_dataset, 1, **config.crop_options())
    model = OracleModel(bop_dataset)
    say(
        f"scene 000001, object {crops.obj_id}, {len(crops)} views, crop {crops.res} px, "
        f"device {device}, {torch.get_num_threads()} threads, {repeats} runs per setting"
    )
    report = _stage_report(crops, model, bop_dataset, config, preset, repeats, device, thread_line)
    if device == "cpu":
        say("the same pose on 1 thread?")
        report["thread_independence"] = thread_independence(
            crops, model, bop_dataset, config, device
        )
    if load:
        say(f"under load: {load} busy processes")
        loaded = _under_load(crops, model, bop_dataset, config, repeats, device, threads, load)
        loaded_total = loaded.pop("total_s")
        report["load"] = loaded
        report["loaded_total_s"] = loaded_total
        report["load_ratio"] = loaded_total / report["total_s"]
    if scene:
        from episurf_viz.commands.bench_scene import page_latency, scene_split

        say("scene 000001 end to end")
        report.update(scene_split(dataset, preset, torch.get_num_threads()))
        if viewer:
            say("scene 000001 serving: the pages' latency")
            report.update(page_latency(dataset, preset, torch.get_num_threads()))
    if viewer:
        say("viewer latency")
        report["viewer_ms"] = viewer_latency(dataset, device, repeats=repeats)
        report["rerun_ratio"] = report["viewer_ms"]["rerun_s"] / report["total_s"]
    if scaling:
        report["scaling_total_s"] = _scaling(crops, model, bop_dataset, config, device, say)
    return report


def format_report(report: dict[str, Any]) -> str:
    """The stage table as text."""
    lines = [f"{'stage':<20}{'median s':>10}"]
    for k, v in report["stages"].items():
        lines.append(f"{k:<20}{v:>10.3f}")
    lines.append(f"{'total (no model)':<20}{report['total_s']:>10.3f}   ({report['threads']})")
    if "load_ratio" in report:
        lines.append(
            f"{'under load':<20}{report['loaded_total_s']:>10.3f}   "
            f"({report['load']['processes']} busy processes, {report['load']['threads']}; "
            f"{report['load_ratio']:.2f}x quiet)"
        )
    over = report["total_with_memory_trace_s"] / report["total_s"] - 1
    lines.append(
        f"{'with memory trace':<20}{report['total_with_memory_trace_s']:>10.3f}"
        f"   ({100 * over:+.1f} %)"
    )
    lines.append(f"peak RSS {report['peak_rss_mb']:.0f} MB")
    if "scene_wall_s" in report:
        from episurf_viz.commands.bench_scene import format_split

        lines.append(format_split(report))
    if "thread_independence" in report:
        ti = report["thread_independence"]
        same = "bit for bit" if ti["same"] else f"differs by up to {ti['max_diff']:.2g}"
        lines.append(f"pose on {ti['threads'][0]} and {ti['threads'][1]} threads: {same}")
    if "viewer_ms" in report:
        v = report["viewer_ms"]
        lines.append(
            f"viser debugger: step a draw {v['step_ms']:.1f} ms, probe a pixel "
            f"{v['probe_ms']:.1f} ms (mean of {v['n']}); Re-run with another seed "
            f"{v['rerun_s']:.2f} s ({report['rerun_ratio']:.2f}x the total; the command's run "
            f"{v['estimate_s']:.2f} s with its dataset, model and crops)"
        )
    for what, rows in report.get("scaling_total_s", {}).items():
        lines.append(f"total s vs {what}: " + ", ".join(f"{k}: {v:.2f}" for k, v in rows.items()))
    return "\n".join(lines)


def write_json(report: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(report, indent=2))
