"""The ``episurf-viz`` command line: argparse and dispatch (the commands: ``commands.py``,
``eval/command.py``, ``train.py``)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from core.errors import DataError
from core.kernels.allocator import keep_freed_memory
from episurf_viz import checks, detections_command
from episurf_viz.cli_args import (
    dataset_arg,
    detections_arg,
    model_arg,
    port_arg,
    preset_arg,
    seed_arg,
    threads_arg,
    views_arg,
)
from episurf_viz.commands import cmd_bench, cmd_info, cmd_make_scenes, cmd_open, cmd_scene
from episurf_viz.versions import version_text


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``episurf-viz scene: error: argument --port: ...``), exit 2.

    argparse's own errors print the whole usage first; ours point to ``--help`` instead."""

    def error(self, message: str):  # noqa: D102 (argparse's signature)
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _VersionAction(argparse.Action):
    """``--version``: print :func:`version_text` as it is (argparse's own rewraps lines)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def add_make_scenes_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``make-scenes``."""
    p.add_argument("--out", type=Path, required=True, help="output folder (must be new or empty)")
    p.add_argument(
        "--seed",
        type=checks.seed,
        default=0,
        help=f"scene seed, 0 to {checks.SEED_MAX} (objects never depend on it)",
    )
    scenes, images = checks.count_to(checks.SCENES_MAX), checks.count_to(checks.IMAGES_MAX)
    p.add_argument(
        "--scenes",
        type=scenes,
        default=4,
        help=f"number of scenes, {checks.range_text(scenes)} (%(default)s)",
    )
    p.add_argument(
        "--views",
        type=images,
        default=12,
        help=f"images per scene, {checks.range_text(images)} (%(default)s)",
    )
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out folder")


def add_info_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``info``."""
    dataset_arg(p)
    p.add_argument(
        "scene", nargs="?", type=checks.scene_id, default=None, help="also list this scene's groups"
    )
    views_arg(p)
    detections_arg(
        p,
        "also summarise the file (objects, score range) and, per scene (only SCENE's if given) "
        "and image, how many detections match a GT instance of their object (box IoU >= 0.5), "
        "are false positives, and how many targets no detection matches; with SCENE each "
        "detection too, with its index (for 'scene --detection'), score and match",
    )


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``scene``: the instance, the estimator, the recording and the viewers."""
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
    detections_arg(
        p,
        "estimate a set linked from the detections instead: each detection of one object "
        "(--obj-id, default that of the highest-scoring detection) in one view group "
        "(--group, default that detection's) estimated alone with --preset's parameters, "
        "linked across views, and EpiSurfEmb run on the chosen set's crops (its detections' "
        "and, in views without one, its projected boxes'); errors against the GT instance "
        "the set matches (same object, box IoU >= 0.5), none for a false positive",
    )
    p.add_argument(
        "--detection",
        type=checks.index,
        default=None,
        metavar="K",
        help="with --detections: a one-view run of the detection's crop (EpiSurfEmb's "
        "single-view branch) instead; K: its index among the scene's detections in the "
        "file, >= 0 ('info --detections' lists them); in place of --group and --obj-id",
    )
    p.add_argument(
        "--link-set",
        type=checks.index,
        default=None,
        metavar="S",
        help="with --detections: the linked set to estimate, its index in linking order, "
        ">= 0 (default: the set of the highest-scoring detection)",
    )
    p.add_argument(
        "--link-estimates",
        choices=("one-view", "surfemb", "surfemb-depth"),
        default="one-view",
        help="with --detections: the single-view estimates that are linked: one-view "
        "(EpiSurfEmb's single-view branch with --preset's parameters, the default), surfemb "
        "(SurfEmb's infer.py configuration) or surfemb-depth (that, depth-refined), the "
        "estimates eval --link-estimates links",
    )
    model_arg(p)
    preset_arg(p)
    seed_arg(p)
    p.add_argument(
        "--device",
        type=checks.device,
        default="cpu",
        help="torch device this machine has (cpu, cuda, cuda:1, ...)",
    )
    threads_arg(p)
    draws = checks.count0_to(checks.DRAWS_MAX)
    p.add_argument(
        "--draws",
        type=draws,
        default=8,
        help=f"sample draws recorded in full, {checks.range_text(draws)} (%(default)s; ~20 ms "
        "and ~2 MB of memory each; the debugger recomputes any other of the run's draws on "
        "demand)",
    )
    p.add_argument("--save", type=Path, default=None, help="write the recording to FILE.rrd")
    p.add_argument("--force", action="store_true", help="overwrite an existing --save file")
    p.add_argument("--no-serve", action="store_true", help="write the recording and exit")
    p.add_argument(
        "--profile",
        action="store_true",
        help="print where the wall time went (start-up and imports, checks, each stage, the "
        "recording) as one line 'profile: {JSON of seconds}'",
    )
    port_arg(p, "--port", 8080, "viser debugger port")
    port_arg(p, "--rerun-port", 9090, "rerun web viewer port")


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``bench``."""
    dataset_arg(p)
    preset_arg(p)
    repeats, load = checks.count_to(checks.REPEATS_MAX), checks.count0_to(checks.LOAD_MAX)
    p.add_argument(
        "--repeats",
        type=repeats,
        default=3,
        help=f"runs per setting, {checks.range_text(repeats)} (median of %(default)s)",
    )
    p.add_argument("--device", type=checks.device, default="cpu", help="torch device")
    threads_arg(p, " (again under --load)")
    p.add_argument(
        "--load",
        type=load,
        default=0,
        help="also time the estimate beside N busy processes of its own (load_ratio), "
        f"{checks.range_text(load)}",
    )
    p.add_argument("--no-scaling", action="store_true", help="skip the scaling runs")
    p.add_argument("--no-viewer", action="store_true", help="skip the viewer latency runs")
    p.add_argument(
        "--no-scene",
        action="store_true",
        help="skip the end-to-end 'scene 000001 --no-serve --save' run (scene_wall_s)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    p.add_argument("--force", action="store_true", help="overwrite an existing --json file")


def add_open_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``open``."""
    p.add_argument("file", type=Path, help="recording written by 'scene --save'")
    port_arg(p, "--port", 9090, "web viewer port")


def build_parser() -> argparse.ArgumentParser:
    """The ``episurf-viz`` parser: ``--version`` and one sub-command each, whose ``func`` runs
    it (``args.func(args)``)."""
    from episurf_viz.eval.command import add_eval_arguments, eval_command
    from episurf_viz.train import add_train_arguments, train_command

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
    commands = [
        (
            "make-scenes",
            "generate a procedural T-LESS-like BOP dataset",
            add_make_scenes_arguments,
            cmd_make_scenes,
        ),
        (
            "make-detections",
            "write a SIMULATED detector's BOP detections file from a dataset's GT",
            detections_command.add_arguments,
            detections_command.run,
        ),
        (
            "info",
            "list a dataset's objects, scenes and multi-view groups (and --detections' matches)",
            add_info_arguments,
            cmd_info,
        ),
        (
            "scene",
            "estimate one instance's (or one detection's) pose and show every stage",
            add_scene_arguments,
            cmd_scene,
        ),
        (
            "bench",
            "time every estimator stage (the reference preset by default)",
            add_bench_arguments,
            cmd_bench,
        ),
        (
            "eval",
            "BOP metrics (AR) on every multi-view group, worst cases",
            add_eval_arguments,
            eval_command,
        ),
        (
            "train",
            "train the compact correspondence model on synthetic renders",
            add_train_arguments,
            train_command,
        ),
        (
            "open",
            "serve the rerun web viewer for a saved .rrd recording",
            add_open_arguments,
            cmd_open,
        ),
    ]
    for name, help_text, add_arguments, func in commands:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(func=func)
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
