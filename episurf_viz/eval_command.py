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
    dataset_arg(p)
    p.add_argument(
        "--scenes", type=checks.index, nargs="*", default=None, help="scene ids (default all)"
    )
    model_arg(p)
    preset_arg(p)
    p.add_argument("--views", type=checks.count, default=4, help="views per group (>= 1)")
    p.add_argument("--seed", type=checks.seed, default=0, help=seed_help)
    p.add_argument("--out", type=Path, default=Path("results.csv"), help="BOP results CSV")
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.add_argument(
        "--workers", type=checks.count, default=1, help="parallel worker processes (>= 1)"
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
        "--force",
        action="store_true",
        help="overwrite existing --out/--json files and discard an earlier partial run",
    )


def eval_command(args: argparse.Namespace) -> int:
    """BOP metrics over every multi-view group; the paper's table and the worst cases."""
    import json

    from core.bop import BopDataset
    from episurf_viz.evaluate import (
        DEPTH_VARIANTS,
        EvalSettings,
        format_summary,
        list_sets,
        parse_variants,
        plan_eval,
        run_eval,
    )
    from episurf_viz.scene_run import resolve_model_spec

    # output folders first (cheap), then the inputs, then whether the outputs may be replaced
    outputs = [(args.out, "--out")] + ([(args.json, "--json")] if args.json is not None else [])
    for path, option in outputs:
        checks.check_output_file(path, option, force=True)
    if args.json is not None and args.json.resolve() == args.out.resolve():
        raise DataError(f"--json {args.json}: the same file as --out")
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
    plan = plan_eval(settings, args.scenes, args.out, limit=args.limit, force=args.force)
    for path, option in [*plan.outputs(), *outputs[1:]]:
        checks.check_output_file(path, option, force=args.force, exists_ok=plan.resumes)
    print(f"model: {model}")
    from episurf_viz.threads import choose_threads

    threads, line = choose_threads(args.threads, args.workers)
    print(line)
    if args.ray is not None:
        where = "a local Ray instance" if args.ray == "local" else f"the Ray cluster {args.ray}"
        print(f"backend: Ray tasks on {where}, {threads} thread(s) each")

    from tqdm import tqdm

    bar: list[tqdm] = []
    try:

        def progress(done: int, total: int, failed: int) -> None:
            if not bar:  # created at the first report, so a resumed run's ETA counts new sets
                bar.append(tqdm(desc="instance sets", unit="set", total=total, initial=done))
            bar[0].update(done + failed - bar[0].n)
            bar[0].set_postfix(failed=failed, refresh=True)

        summary = run_eval(
            settings,
            args.scenes,
            args.out,
            workers=args.workers,
            limit=args.limit,
            progress=progress,
            force=args.force,
            threads=threads,
            ray=args.ray,
        )
    finally:
        if bar:
            bar[0].close()
    print(format_summary(summary, profile=args.profile))
    print(f"wrote {args.out} (and the single-view / multi-view variants beside it)")
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(summary, indent=2))
        print(f"wrote {args.json}")
    if summary["failed"]:
        print(f"{len(summary['failed'])} set(s) failed (listed above); exit code 1")
        return 1
    return 0
