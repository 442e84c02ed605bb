"""``episurf-viz eval``: its options and the command (the work is in ``evaluate``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from core.errors import DataError
from episurf_viz import checks
from episurf_viz.cli_args import (
    dataset_arg,
    model_arg,
    preset_arg,
    threads_arg,
    write_text_atomic,
)
from episurf_viz.paths import sample_scenes_path


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``eval``."""
    seed_help = f"seed of every random draw, 0 to {checks.SEED_MAX} (default %(default)s)"
    views = checks.count_to(checks.VIEWS_MAX)
    workers = checks.count_to(checks.WORKERS_MAX)
    dataset_arg(p)
    p.add_argument(
        "--scenes", type=checks.index, nargs="*", default=None, help="scene ids (default all)"
    )
    model_arg(p)
    preset_arg(p)
    p.add_argument(
        "--views", type=views, default=4, help=f"views per group, {checks.range_text(views)} (4)"
    )
    p.add_argument("--seed", type=checks.seed, default=0, help=seed_help)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="BOP results CSV of the refined multi-view row, the other rows beside it as "
        "OUT-STEM.<row>.csv; finished sets are kept in OUT.partial.jsonl until the run "
        "completes, for a resume (default: none, the table is only printed and nothing is "
        "written)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.add_argument(
        "--records",
        type=Path,
        default=None,
        help="also write every set's full record (poses, errors against every GT, "
        "diagnostics, profile), one JSON line per set, to compare runs row by row",
    )
    p.add_argument(
        "--workers",
        type=workers,
        default=1,
        help=f"parallel worker processes, {checks.range_text(workers)} (a local run uses at most "
        "one per core and one per set)",
    )
    threads_arg(p, ", shared by the workers (workers x threads never exceeds the cores)")
    p.add_argument(
        "--limit", type=checks.count, default=None, help="only the first N instance sets (>= 1)"
    )
    p.add_argument("--no-diagnostics", action="store_true", help="skip the stage diagnostics")
    p.add_argument(
        "--variants",
        default=None,
        help="rows to compute, comma-separated (default: all): single-view, "
        "single-view-depth, single-view-mv-refined, single-view-depth-mv-refined, multi-view, "
        "multi-view-refined (the depth rows need the dataset's depth images)",
    )
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run the sets as Ray tasks (pip install -e '.[cluster]'): on a local Ray instance "
        "with --workers x --threads CPUs, or on the running cluster at ADDRESS (e.g. auto, or "
        "HEAD_IP:6379, see README)",
    )
    p.add_argument(
        "--profile", action="store_true", help="print the seconds per part of a set (mean)"
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="start over: discard OUT.partial.jsonl (the finished sets of an interrupted or "
        "failed run) instead of resuming from it",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite existing --out/--json/--records files; implies --fresh",
    )


def _check_distinct(paths: list[tuple[Path, str]]) -> None:
    """DataError if two of the files a run writes are the same file."""
    seen: dict[Path, str] = {}
    for path, option in paths:
        key = path.resolve()
        if key in seen:
            raise DataError(f"{option} {path}: the same file as {seen[key]}")
        seen[key] = f"{option} {path}"


def _local_workers(args: argparse.Namespace) -> int:
    """``--workers``, at most one per core of this machine when the sets run here (a process
    pool or a local Ray instance; a cluster's own resources decide there): more would only
    share the cores, at ~1 GB of memory each. Says so in a line when it clamps."""
    if args.ray not in (None, "local"):
        return args.workers
    from episurf_viz.threads import cpu_cores

    cores = cpu_cores()
    if args.workers <= cores:
        return args.workers
    print(f"--workers {args.workers}: this machine has {cores} cores; running {cores} workers")
    return cores


def _wrote(paths: list[Path]) -> str:
    return "wrote " + ", ".join(str(p) for p in paths)


def eval_command(args: argparse.Namespace) -> int:
    """BOP metrics over every multi-view group; the paper's table and the worst cases."""
    import json
    import sys

    from core.data.bop import BopDataset
    from episurf_viz.evaluate import (
        DEPTH_VARIANTS,
        EvalSettings,
        finish_partial,
        format_summary,
        list_sets,
        parse_variants,
        partial_path,
        plan_eval,
        run_eval,
    )
    from episurf_viz.scene_run import resolve_model_spec

    # output folders first (cheap), then the inputs, then whether the outputs may be replaced
    extra = [(p, o) for p, o in [(args.json, "--json"), (args.records, "--records")] if p]
    outputs = ([(args.out, "--out")] if args.out is not None else []) + extra
    for path, option in outputs:
        checks.check_output_file(path, option, force=True)
    ds_path = str((args.dataset or sample_scenes_path()).resolve())
    ds = BopDataset(ds_path, split=args.split)
    model = resolve_model_spec(args.model, ds)
    variants = parse_variants(args.variants)
    if set(variants) & set(DEPTH_VARIANTS):
        scenes = sorted({s.scene_id for s in list_sets(ds, args.scenes, args.views)})
        no_depth = [i for i in scenes if not (ds.scene(i).path / "depth").is_dir()]
        if no_depth and args.variants is not None:
            raise DataError(
                f"--variants {args.variants}: the depth rows need depth images; "
                f"{ds.scene(no_depth[0]).path / 'depth'} does not exist"
            )
        if no_depth:
            variants = tuple(v for v in variants if v not in DEPTH_VARIANTS)
            print(f"no depth images in scene {no_depth[0]:06d}: the depth rows are left out")
    settings = EvalSettings(
        dataset=ds_path,
        split=args.split,
        model=model,
        views=args.views,
        seed=args.seed,
        diagnostics=not args.no_diagnostics,
        preset=args.preset,
        variants=variants,
    )
    fresh = args.fresh or args.force
    plan = plan_eval(settings, args.scenes, args.out, limit=args.limit, fresh=fresh)
    written = [*plan.outputs(), *extra]
    if args.out is not None:
        _check_distinct([*written, (partial_path(args.out), "--out's partial file")])
    else:
        _check_distinct(written)
    for path, option in written:
        checks.check_output_file(path, option, force=args.force, exists_ok=plan.resumes)
    print(f"model: {model}")
    print(f"preset: {settings.preset}")
    workers = _local_workers(args)
    from episurf_viz.threads import choose_threads

    threads, line = choose_threads(args.threads, workers)
    print(line)
    if args.ray is not None:
        where = "a local Ray instance" if args.ray == "local" else f"the Ray cluster {args.ray}"
        print(f"backend: Ray tasks on {where}, {threads} thread(s) each")
    if args.out is None:
        print("no --out: no BOP results files, and no partial file to resume an interrupted run")
    start = plan.start_line()
    if start:
        print(start)

    from tqdm import tqdm

    bar: list[tqdm] = []
    try:

        def progress(done: int, total: int, failed: int) -> None:
            if not bar:  # created at the first report, so a resumed run's ETA counts new sets
                bar.append(tqdm(desc="instance sets", unit="set", total=total, initial=done))
            bar[0].update(done + failed - bar[0].n)
            bar[0].set_postfix(failed=failed, refresh=True)

        summary, records = run_eval(
            settings, plan, workers=workers, progress=progress, threads=threads, ray=args.ray
        )
    except KeyboardInterrupt:
        if plan.partial is not None and plan.partial.exists():
            print(
                f"episurf-viz: the finished sets are kept in {plan.partial}; the same command "
                "resumes from them (--fresh starts over)",
                file=sys.stderr,
            )
        raise
    finally:
        if bar:
            bar[0].close()
    print(format_summary(summary, profile=args.profile))
    files = [Path(p) for p in summary["results_files"]]
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(summary, indent=2))
        files.append(args.json)
    if args.records is not None:
        write_text_atomic(args.records, "".join(json.dumps(r) + "\n" for r in records))
        files.append(args.records)
    if files:
        print(_wrote(files))
    kept = finish_partial(plan, summary)
    if kept:
        print(kept)
    if summary["failed"]:
        print(f"{len(summary['failed'])} set(s) failed (listed above); exit code 1")
        return 1
    return 0
