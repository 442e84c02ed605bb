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
        "--force",
        action="store_true",
        help="overwrite existing --out/--json files and discard an earlier partial run",
    )


def eval_command(args: argparse.Namespace) -> int:
    """BOP metrics over every multi-view group; the paper's table and the worst cases."""
    import json

    from core.bop import BopDataset
    from episurf_viz.evaluate import EvalSettings, format_summary, plan_eval, run_eval
    from episurf_viz.scene_run import resolve_model_spec

    # output folders first (cheap), then the inputs, then whether the outputs may be replaced
    outputs = [(args.out, "--out")] + ([(args.json, "--json")] if args.json is not None else [])
    for path, option in outputs:
        checks.check_output_file(path, option, force=True)
    if args.json is not None and args.json.resolve() == args.out.resolve():
        raise DataError(f"--json {args.json}: the same file as --out")
    ds_path = str((args.dataset or sample_scenes_path()).resolve())
    model = resolve_model_spec(args.model, BopDataset(ds_path, split=args.split))
    settings = EvalSettings(
        dataset=ds_path,
        split=args.split,
        model=model,
        views=args.views,
        seed=args.seed,
        diagnostics=not args.no_diagnostics,
        preset=args.preset,
    )
    plan = plan_eval(settings, args.scenes, args.out, limit=args.limit, force=args.force)
    for path, option in [*plan.outputs(), *outputs[1:]]:
        checks.check_output_file(path, option, force=args.force, exists_ok=plan.resumes)
    print(f"model: {model}")
    from episurf_viz.threads import choose_threads

    threads, line = choose_threads(args.threads, args.workers)
    print(line)

    from tqdm import tqdm

    with tqdm(desc="instance sets", unit="set") as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        summary = run_eval(
            settings,
            args.scenes,
            args.out,
            workers=args.workers,
            limit=args.limit,
            progress=progress,
            force=args.force,
            threads=threads,
        )
    print(format_summary(summary))
    print(f"wrote {args.out} (and the single-view / multi-view variants beside it)")
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(summary, indent=2))
        print(f"wrote {args.json}")
    return 0
