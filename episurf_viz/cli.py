"""The ``episurf-viz`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from core import __version__
from core.errors import DataError
from episurf_viz.paths import sample_scenes_path


def _dataset_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="BOP dataset folder (default: the shipped sample scenes)",
    )
    p.add_argument("--split", default=None, help="split folder (default: test, test_primesense)")


def _open_dataset(args: argparse.Namespace):
    from core.bop import BopDataset

    return BopDataset(args.dataset or sample_scenes_path(), split=args.split)


def cmd_make_scenes(args: argparse.Namespace) -> int:
    """Write a procedural T-LESS-like BOP dataset."""
    from tqdm import tqdm

    from core.synth.scenes import make_dataset

    with tqdm(total=args.scenes * args.views, unit="view", desc="rendering") as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        out = make_dataset(
            args.out,
            seed=args.seed,
            n_scenes=args.scenes,
            n_views=args.views,
            progress=progress,
            overwrite=args.force,
        )
    print(f"wrote a BOP dataset with {args.scenes} scenes to {out}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """Summarise a dataset: objects, scenes, and the multi-view groups of a scene."""
    from core.groups import linked_instances, scene_groups

    ds = _open_dataset(args)
    print(f"dataset {ds.root}  (models: {ds.models_path.name}, split: {ds.split_path.name})")
    print(f"{len(ds.objects)} objects:")
    for o in ds.objects.values():
        sym = []
        if len(o.symmetries_discrete):
            sym.append(f"{len(o.symmetries_discrete)} discrete")
        if o.symmetries_continuous:
            sym.append(f"{len(o.symmetries_continuous)} continuous")
        print(
            f"  obj {o.obj_id:3d}  diameter {o.diameter:7.1f} mm  symmetries: "
            f"{', '.join(sym) or 'none'}"
        )
    print(f"{len(ds.scene_ids)} scenes: {', '.join(f'{s:06d}' for s in ds.scene_ids)}")
    scenes = [args.scene] if args.scene is not None else []
    for sid in scenes:
        for g in scene_groups(ds, sid, n_views=args.views):
            print(f"scene {int(sid):06d} group {g.group_id}: images {list(g.im_ids)}")
            for inst in linked_instances(ds, g):
                print(
                    f"    GT {inst.gt_id:2d}  obj {inst.obj_id:3d}  visible in {list(inst.im_ids)}"
                )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="episurf-viz",
        description="Visual debugger for EpiSurfEmb multi-view object pose estimation.",
    )
    parser.add_argument("--version", action="version", version=f"episurf-viz {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("make-scenes", help="generate a procedural T-LESS-like BOP dataset")
    p.add_argument("--out", type=Path, required=True, help="output folder (must be new or empty)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (objects never depend on it)")
    p.add_argument("--scenes", type=int, default=4, help="number of scenes")
    p.add_argument("--views", type=int, default=12, help="views per scene")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out folder")
    p.set_defaults(func=cmd_make_scenes)

    p = sub.add_parser("info", help="list a dataset's objects, scenes and multi-view groups")
    _dataset_arg(p)
    p.add_argument("scene", nargs="?", default=None, help="also list this scene's groups")
    p.add_argument("--views", type=int, default=4, help="views per group")
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except DataError as e:
        print(f"episurf-viz: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("episurf-viz: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
