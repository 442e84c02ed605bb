"""The ``episurf-viz`` command line."""

from __future__ import annotations

import argparse
import contextlib
import logging
import shutil
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from core.allocator import keep_freed_memory
from core.errors import DataError
from episurf_viz import checks
from episurf_viz.cli_args import dataset_arg, model_arg, preset_arg, threads_arg
from episurf_viz.paths import sample_scenes_path
from episurf_viz.versions import version_text


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``episurf-viz scene: error: argument --port: ...``), exit 2.

    argparse's own errors print the whole usage first; ours point to ``--help`` instead."""

    def error(self, message: str):  # noqa: D102 (argparse's signature)
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _open_dataset(args: argparse.Namespace):
    from core.bop import BopDataset

    return BopDataset(args.dataset or sample_scenes_path(), split=args.split)


def cmd_make_scenes(args: argparse.Namespace) -> int:
    """Write a procedural T-LESS-like BOP dataset."""
    from tqdm import tqdm

    from core.synth.scenes import make_dataset

    checks.check_output_folder(args.out, "--out")
    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        raise DataError(f"--out {args.out} is not empty; pass --force to overwrite the dataset")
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
    objects = ds.objects  # every problem with the files is reported before anything is printed
    scenes = [args.scene] if args.scene is not None else []
    for sid in scenes:
        groups = scene_groups(ds, sid, n_views=args.views)
        for g in groups:
            linked_instances(ds, g)
    print(f"dataset {ds.root}  (models: {ds.models_path.name}, split: {ds.split_path.name})")
    print(f"{len(objects)} objects:")
    for o in objects.values():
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
    for sid in scenes:
        for g in scene_groups(ds, sid, n_views=args.views):
            print(f"scene {int(sid):06d} group {g.group_id}: images {list(g.im_ids)}")
            for inst in linked_instances(ds, g):
                print(
                    f"    GT {inst.gt_id:2d}  obj {inst.obj_id:3d}  visible in {list(inst.im_ids)}"
                )
    return 0


def _stage_bar(desc: str):
    """A tqdm bar that advances once per estimator stage name it is called with."""
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, unit="stage", bar_format="{desc}{elapsed}")  # "desc: 00:02"

    def say(stage: str) -> None:
        bar.set_description(f"{desc}: {stage}")
        bar.update(1)

    return bar, say


def summary_lines(sr) -> list[str]:
    """What the run found, in a few lines (also printed by the viewers)."""
    res = sr.run.result
    c = sr.crops
    lines = [
        f"scene {sr.scene_id:06d} group {sr.group.group_id}: object {c.obj_id} (GT {c.gt_id}) "
        f"in {len(c)} views {list(sr.instance.im_ids)}; {res.method}",
        f"model: {sr.model.name} ({sr.model_spec})",
    ]
    if res.errors:
        e = res.errors
        lines.append(
            f"error vs GT: MSSD {e['mssd_mm']:.2f} mm ({100 * e['mssd_mm'] / sr.diameter:.1f} % "
            f"of {sr.diameter:.0f} mm), MSPD {e['mspd_px']:.2f} px, rotation {e['rot_deg']:.2f} "
            f"deg, translation {e['trans_mm']:.2f} mm"
        )
    from core.trace import Refinement

    ref = sr.trace.get(Refinement)
    if ref is not None:
        lines.append(
            f"refinement: {len(ref.poses) - 1} iterations, pose score {ref.score_start:.3f} -> "
            f"{ref.score_end:.3f}: "
            + ("kept" if ref.accepted else "rejected (the estimate is the unrefined pose)")
        )
    lines.append("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in res.timings.items()))
    return lines


def _check_scene_inputs(args: argparse.Namespace) -> None:
    """What ``scene`` reads, checked before the estimate (and the dataset before torch is
    imported): the dataset's files for the chosen instance (cameras, GT, models info, mesh)
    and the model file (read weights-only). DataError (one line) on the first problem."""
    from core.bop import BopDataset
    from core.crops import select_instance

    ds = BopDataset(args.dataset or sample_scenes_path(), split=args.split)
    _, inst = select_instance(
        ds, int(args.scene_id), group=args.group, obj_id=args.obj_id, instance=args.instance
    )
    scene = ds.scene(inst.scene_id)
    for im_id in inst.im_ids:
        scene.camera(im_id)
        scene.gt(im_id)
    ds.mesh(inst.obj_id)
    if args.model is not None and args.model != "oracle":
        path = Path(args.model)
        if path.is_dir():
            raise DataError(f"--model {args.model} is a folder; expected a model file or 'oracle'")
        if not path.is_file():
            raise DataError(f"--model {args.model}: no such file (use 'oracle' or a checkpoint)")
    from episurf_viz.scene_run import resolve_model_spec

    spec = resolve_model_spec(args.model, ds)
    if spec != "oracle":  # a model file is read (weights only) before the crops are built
        from core.models.checkpoint import load_model_file

        load_model_file(spec, ds, device=args.device)


def _check_ports_free(*ports_options: tuple[int, str]) -> None:
    """DataError if a chosen (non-zero) port is taken or two options name the same port."""
    from episurf_viz.rerun_sink import port_free

    seen: dict[int, str] = {}
    for port, option in ports_options:
        if not port:
            continue
        if port in seen:
            raise DataError(f"{option} {port}: the same port as {seen[port]}")
        seen[port] = option
        if not port_free(port):
            raise DataError(f"{option} {port}: port in use on 127.0.0.1; pick another")


def cmd_scene(args: argparse.Namespace) -> int:
    """Run the estimator on one instance and record / serve every stage."""
    import tempfile

    if args.save is not None:
        if args.save.suffix != ".rrd":
            raise DataError(f"--save {args.save}: the recording file must end in .rrd")
        checks.check_output_file(args.save, "--save", force=args.force)
    if not args.no_serve:
        _check_ports_free((args.port, "--port"), (args.rerun_port, "--rerun-port"))
    _check_scene_inputs(args)

    from core.config import preset_config
    from episurf_viz.scene_run import run_scene
    from episurf_viz.threads import apply_threads

    print(apply_threads(args.threads))
    bar, say = _stage_bar("estimating")
    try:
        sr = run_scene(
            args.scene_id,
            dataset=args.dataset,
            split=args.split,
            group=args.group,
            obj_id=args.obj_id,
            instance=args.instance,
            model=args.model,
            seed=args.seed,
            device=args.device,
            draws=args.draws,
            config=preset_config(args.preset, seed=args.seed),
            progress=say,
        )
    finally:
        bar.close()
    for line in summary_lines(sr):
        print(line)

    from episurf_viz.rerun_sink import free_port, serve_recording, write_recording

    temp_dir: Path | None = None
    rrd = args.save
    if rrd is None:  # a recording only for serving: removed when the command ends
        temp_dir = Path(tempfile.mkdtemp(prefix="episurf-viz-"))
        rrd = temp_dir / f"scene_{sr.scene_id:06d}.rrd"
    try:
        write_recording(sr, rrd, force=args.force)
        print(f"recording: {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
        if args.no_serve:
            temp_dir = None  # the printed recording is this command's result: kept
            return 0

        from episurf_viz.viser_app import ViserDebugger

        viewer = serve_recording(rrd, port=args.rerun_port)
        debugger = None
        try:
            debugger = ViserDebugger(sr, port=args.port or free_port())
            print(f"viser debugger:     {debugger.url}")
            print(f"rerun web viewer:   {viewer.url}")
            print("press Ctrl+C to stop")
            try:
                debugger.wait()
            except KeyboardInterrupt:
                pass
        finally:
            if debugger is not None:
                debugger.stop()
            viewer.stop()
        return 0
    finally:
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)


def cmd_open(args: argparse.Namespace) -> int:
    """Serve the rerun web viewer for a saved recording."""
    from episurf_viz.rerun_sink import check_recording, serve_recording

    check_recording(args.file)
    viewer = serve_recording(args.file, port=args.port)
    print(f"rerun web viewer: {viewer.url}")
    print("press Ctrl+C to stop")
    try:
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Time the estimator's stages on sample scene 000001 (paper defaults, null trace)."""
    if args.json is not None:
        checks.check_output_file(args.json, "--json", force=args.force)
    from episurf_viz.bench import format_report, run_bench, write_json

    report = run_bench(
        args.dataset,
        preset=args.preset,
        threads=args.threads,
        load=args.load,
        repeats=args.repeats,
        device=args.device,
        scaling=not args.no_scaling,
        viewer=not args.no_viewer,
    )
    print(format_report(report))
    if args.json is not None:
        write_json(report, args.json)
        print(f"wrote {args.json}")
    return 0


class _VersionAction(argparse.Action):
    """``--version``: print :func:`version_text` as it is (argparse's own rewraps lines)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="episurf-viz",
        description="Visual debugger for EpiSurfEmb multi-view object pose estimation.",
    )
    parser.add_argument(
        "--version",
        action=_VersionAction,
        help="print the version of episurf-viz and of the packages a run depends on",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    seed_help = f"seed of every random draw, 0 to {checks.SEED_MAX} (default %(default)s)"
    port_range = f"0 to {checks.PORT_MAX}, 0: any free port"

    p = sub.add_parser("make-scenes", help="generate a procedural T-LESS-like BOP dataset")
    p.add_argument("--out", type=Path, required=True, help="output folder (must be new or empty)")
    p.add_argument(
        "--seed",
        type=checks.seed,
        default=0,
        help=f"scene seed, 0 to {checks.SEED_MAX} (objects never depend on it)",
    )
    p.add_argument("--scenes", type=checks.count, default=4, help="number of scenes (>= 1)")
    p.add_argument("--views", type=checks.count, default=12, help="views per scene (>= 1)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out folder")
    p.set_defaults(func=cmd_make_scenes)

    p = sub.add_parser("info", help="list a dataset's objects, scenes and multi-view groups")
    dataset_arg(p)
    p.add_argument(
        "scene", nargs="?", type=checks.scene_id, default=None, help="also list this scene's groups"
    )
    p.add_argument("--views", type=checks.count, default=4, help="views per group (>= 1)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("scene", help="estimate one instance's pose and show every stage")
    p.add_argument("scene_id", type=checks.scene_id, help="scene id, e.g. 000001")
    dataset_arg(p)
    p.add_argument(
        "--group", type=checks.index, default=None, help="view group, >= 0 (default: first 4-view)"
    )
    who = p.add_mutually_exclusive_group()
    who.add_argument(
        "--obj-id", type=checks.index, default=None, help="first instance of this object"
    )
    who.add_argument(
        "--instance", type=checks.index, default=None, help="instance by GT index (>= 0)"
    )
    model_arg(p)
    preset_arg(p)
    p.add_argument("--seed", type=checks.seed, default=0, help=seed_help)
    p.add_argument(
        "--device",
        type=checks.device,
        default="cpu",
        help="torch device this machine has (cpu, cuda, cuda:1, ...)",
    )
    threads_arg(p)
    p.add_argument(
        "--draws", type=checks.count0, default=8, help="sample draws recorded in full (>= 0)"
    )
    p.add_argument("--save", type=Path, default=None, help="write the recording to FILE.rrd")
    p.add_argument("--force", action="store_true", help="overwrite an existing --save file")
    p.add_argument("--no-serve", action="store_true", help="write the recording and exit")
    p.add_argument(
        "--port", type=checks.port, default=8080, help=f"viser debugger port ({port_range})"
    )
    p.add_argument(
        "--rerun-port",
        type=checks.port,
        default=9090,
        help=f"rerun web viewer port ({port_range})",
    )
    p.set_defaults(func=cmd_scene)

    p = sub.add_parser("bench", help="time every estimator stage (paper defaults)")
    dataset_arg(p)
    preset_arg(p)
    p.add_argument(
        "--repeats", type=checks.count, default=3, help="runs per setting, >= 1 (median)"
    )
    p.add_argument("--device", type=checks.device, default="cpu", help="torch device")
    threads_arg(p, " (again under --load)")
    p.add_argument(
        "--load",
        type=checks.count0,
        default=0,
        help="also time the estimate beside N busy processes of its own (load_ratio)",
    )
    p.add_argument("--no-scaling", action="store_true", help="skip the scaling runs")
    p.add_argument("--no-viewer", action="store_true", help="skip the viewer latency runs")
    p.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    p.add_argument("--force", action="store_true", help="overwrite an existing --json file")
    p.set_defaults(func=cmd_bench)

    from episurf_viz.eval_command import add_eval_arguments, eval_command

    p = sub.add_parser("eval", help="BOP metrics (AR) on every multi-view group, worst cases")
    add_eval_arguments(p)
    p.set_defaults(func=eval_command)

    from episurf_viz.train import add_train_arguments, train_command

    p = sub.add_parser("train", help="train the compact correspondence model on synthetic renders")
    add_train_arguments(p)
    p.set_defaults(func=train_command)

    p = sub.add_parser("open", help="serve the rerun web viewer for a saved .rrd recording")
    p.add_argument("file", type=Path, help="recording written by 'scene --save'")
    p.add_argument("--port", type=checks.port, default=9090, help=f"web viewer port ({port_range})")
    p.set_defaults(func=cmd_open)
    return parser


@contextlib.contextmanager
def _interrupts_raise():
    """Ctrl+C and SIGTERM raise KeyboardInterrupt, so that servers and recordings shut down
    cleanly (child viewers stopped, files complete) however the command is stopped; also when
    a shell started it in the background with SIGINT ignored. Restores the handlers after."""

    def _raise(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


class _NoticeFormatter(logging.Formatter):
    """``episurf-viz: notice: <message>`` on one line (library notices, e.g. a rebuilt cache)."""

    def format(self, record: logging.LogRecord) -> str:
        return "episurf-viz: notice: " + " ".join(record.getMessage().split())


def _log_notices_to_stderr() -> None:
    """Show the library's warnings (``core.*``, ``episurf_viz.*`` loggers) as one-line notices."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_NoticeFormatter())
    for name in ("core", "episurf_viz"):
        log = logging.getLogger(name)
        if not any(isinstance(h.formatter, _NoticeFormatter) for h in log.handlers):
            log.addHandler(handler)
        log.setLevel(logging.WARNING)
        log.propagate = False


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    _log_notices_to_stderr()
    keep_freed_memory()
    try:
        with _interrupts_raise():
            return int(args.func(args) or 0)
    except DataError as e:
        print(f"episurf-viz: error: {' '.join(str(e).split())}", file=sys.stderr)  # one line
        return 2
    except KeyboardInterrupt:
        print("episurf-viz: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
