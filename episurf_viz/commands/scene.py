"""``episurf-viz scene``: one instance's (or one detection's, or a linked set's) estimate, every
stage recorded (rerun) and served (rerun's web viewer and the viser debugger)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from core.errors import DataError
from episurf_viz.commands import checks
from episurf_viz.commands.options import (
    dataset_arg,
    detections_arg,
    model_arg,
    port_arg,
    preset_arg,
    seed_arg,
    threads_arg,
)
from episurf_viz.run.request import SceneRequest

if TYPE_CHECKING:
    from episurf_viz.rerun import LiveRecording, RerunServer
    from episurf_viz.run.scene_run import RunCache
    from episurf_viz.viser.live import LivePage
    from episurf_viz.viser.progress import ProgressPage


def _add_detection_arguments(p: argparse.ArgumentParser) -> None:
    """``scene``'s options for a run from a detections file: the file, one detection, a
    linked set, the estimates that are linked."""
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


def add_arguments(p: argparse.ArgumentParser) -> None:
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
    _add_detection_arguments(p)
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


def _stage_bar(desc: str):
    """A tqdm bar that advances once per estimator stage name it is called with."""
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, unit="stage", bar_format="{desc}{elapsed}")  # "desc: 00:02"

    def say(stage: str) -> None:
        bar.set_description(f"{desc}: {stage}")
        bar.update(1)

    return bar, say


def _check_ports_free(*ports_options: tuple[int, str]) -> None:
    """DataError if a chosen (non-zero) port is taken or two options name the same port."""
    from episurf_viz.rerun import port_free

    seen: dict[int, str] = {}
    for port, option in ports_options:
        if not port:
            continue
        if port in seen:
            raise DataError(f"{option} {port}: the same port as {seen[port]}")
        seen[port] = option
        if not port_free(port):
            raise DataError(f"{option} {port}: port in use on 127.0.0.1; pick another")


class _Profile:
    """Seconds of each part of a command, from the process's start (``scene --profile``)."""

    def __init__(self) -> None:
        self.parts: dict[str, float] = {"start-up and imports": _seconds_since_process_start()}
        self._last = self._t0 = time.perf_counter()

    def mark(self, part: str) -> None:
        """The time since the previous mark goes to ``part``."""
        now = time.perf_counter()
        self.parts[part] = self.parts.get(part, 0.0) + now - self._last
        self._last = now

    def since_start(self, t: float) -> float:
        """``time.perf_counter()`` value ``t`` as seconds since the process started."""
        return self.parts["start-up and imports"] + t - self._t0

    def line(self, shown: dict[str, float] | None = None) -> str:
        """The JSON line; with ``shown`` (Stage button -> ``perf_counter`` when it showed on
        the served page), ``"shown"``: Stage button -> seconds since the process started."""
        wall = sum(self.parts.values())
        out: dict = {**{k: round(v, 3) for k, v in self.parts.items()}, "wall": round(wall, 3)}
        if shown:
            out["shown"] = {k: round(self.since_start(t), 3) for k, t in shown.items()}
        return "profile: " + json.dumps(out)


def _seconds_since_process_start() -> float:
    """Wall seconds since this process started (Linux: its start in ``/proc/self/stat``, in
    clock ticks since boot, against the boot-time clock; 0 elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        since_boot = time.clock_gettime(time.CLOCK_BOOTTIME)
        return max(0.0, since_boot - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError, AttributeError):
        return 0.0


def run(args: argparse.Namespace) -> int:
    """Run the estimator on one instance and record / serve every stage."""
    prof = _Profile() if args.profile else None
    _check_detection_options(args)
    _check_scene_outputs(args)
    if not args.no_serve:
        return _serve_live(args, prof)
    request = SceneRequest.from_args(args)
    import tempfile

    from episurf_viz.rerun import LiveRecording
    from episurf_viz.run.scene_run import RunCache

    cache = RunCache()
    inputs, notes = _prepare_scene_inputs(request, args.threads, cache)
    if prof is not None:
        prof.mark("input checks")
    rrd = args.save
    if rrd is None:  # --no-serve without --save: a new folder, kept (the path is printed)
        rrd = Path(tempfile.mkdtemp(prefix="episurf-viz-")) / f"scene_{inputs.scene_id:06d}.rrd"
    recording = LiveRecording(rrd, force=args.force)
    try:
        _estimate_recorded(args, inputs, notes, prof, cache, recording)
    except Exception:  # a failed stage: the recording keeps the stages done
        if rrd.exists():
            print(f"recording (the stages done): {rrd}")
        raise
    print(f"recording: {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
    if prof is not None:
        prof.mark("recording (view model, rerun log, file)")
        print(prof.line())
    return 0


def _print_summary(args: argparse.Namespace, sr, notes: list[str]) -> None:
    """The run's summary: its detection or linked set, the notes, the result and errors."""
    from episurf_viz.view.summary import summary_lines

    if sr.detection is not None:
        from episurf_viz.run.detection_matching import detection_summary

        print(detection_summary(sr.detection, args.detections))
    if sr.linked is not None:
        from episurf_viz.run.linked_run import linked_summary

        print(linked_summary(sr.linked))
    for line in notes + summary_lines(sr):
        print(line)


def _prepare_scene_inputs(request: SceneRequest, threads: int | str, cache: RunCache):
    """``scene``'s inputs and notes to print: a GT instance's or one detection's
    (:func:`episurf_viz.run.scene_run.prepare_scene`), or, for ``--detections`` without
    ``--detection``, a linked set's (:func:`episurf_viz.run.linked_run.prepare_linked_scene`,
    on ``threads`` with a progress bar over its single-view estimates)."""
    if not request.is_linked:
        from episurf_viz.run.scene_run import prepare_scene

        return prepare_scene(request, cache=cache), []
    from tqdm import tqdm

    from episurf_viz.run.linked_run import prepare_linked_scene
    from episurf_viz.run.threads import apply_threads

    apply_threads(threads)  # before the estimates; printed with the run's
    bar = tqdm(total=None, desc="single-view estimates", unit="detection")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        return prepare_linked_scene(request, progress=progress)
    finally:
        bar.close()


def _check_detection_options(args: argparse.Namespace) -> None:
    """``scene``'s ``--detection`` and ``--link-set`` need ``--detections``, which replaces
    ``--instance``; ``--detection`` (a one-view run) also replaces ``--group``, ``--obj-id``
    and ``--link-set``. DataError (one line) otherwise."""
    if args.detections is None:
        for option in ("detection", "link_set"):
            if getattr(args, option) is not None:
                flag = "--" + option.replace("_", "-")
                raise DataError(f"{flag} picks from the detections of --detections FILE; pass both")
        return
    given = [o for o in ("group", "obj_id", "instance") if getattr(args, o) is not None]
    if args.detection is None:
        given = [o for o in given if o == "instance"]
    elif args.link_set is not None:
        given.append("link_set")
    if given:
        option = "--" + given[0].replace("_", "-")
        what = "a linked set" if given[0] == "link_set" else "a GT instance"
        raise DataError(
            f"{option} chooses {what}, --detections --detection a detection; pass one of them"
            if args.detection is not None
            else f"{option} chooses a GT instance, --detections a detection; pass one of them"
        )


#: ``scene``'s options that choose how a run is shown or kept, not what is estimated: left
#: out of the command a recording stores (the same run served or not records the same),
#: with whether each takes a value.
VIEWER_OPTIONS = {
    "--save": True,
    "--force": False,
    "--no-serve": False,
    "--profile": False,
    "--port": True,
    "--rerun-port": True,
}


def _run_options(argv: list[str]) -> list[str]:
    """``argv`` without :data:`VIEWER_OPTIONS` (``--opt V`` and ``--opt=V`` forms)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        name = a.split("=", 1)[0]
        if name in VIEWER_OPTIONS:
            skip = VIEWER_OPTIONS[name] and "=" not in a
            continue
        out.append(a)
    return out


def _scene_command(args: argparse.Namespace, inputs) -> str:
    """The command line recorded with a scene run: this process's ``episurf-viz`` arguments
    without how it is shown or kept (:data:`VIEWER_OPTIONS`), with what was chosen by
    default named (``--detection K``; a linked set's ``--obj-id``,
    ``--group``, ``--link-set``), so that the recording's command replays the same run."""
    import shlex
    import sys

    argv = ["episurf-viz", *_run_options(sys.argv[1:])]
    if inputs.detection is not None and args.detection is None:
        argv += ["--detection", str(inputs.detection.index)]
    linked = inputs.linked
    if linked is not None:
        for option, value in (
            ("obj_id", linked.obj_id),
            ("group", linked.group.group_id),
            ("link_set", linked.chosen),
        ):
            if getattr(args, option) is None:
                argv += ["--" + option.replace("_", "-"), str(value)]
    return " ".join(shlex.quote(a) for a in argv)


def _check_scene_outputs(args: argparse.Namespace) -> None:
    """``scene``'s outputs, checked before its inputs are read: the ``--save`` file and,
    when serving, the ports. DataError (one line) on the first problem."""
    if args.save is not None:
        if args.save.suffix != ".rrd":
            raise DataError(f"--save {args.save}: the recording file must end in .rrd")
        checks.check_output_file(args.save, "--save", force=args.force)
    if not args.no_serve:
        _check_ports_free((args.port, "--port"), (args.rerun_port, "--rerun-port"))


def _estimate_scene(
    args: argparse.Namespace,
    inputs,
    prof: _Profile | None,
    page=None,
    cache: RunCache | None = None,
    trace=None,
):
    """The traced estimate of prepared inputs (:class:`episurf_viz.run.scene_run.SceneInputs`)
    on ``--threads``, with a progress bar of its stages (and each stage's time in ``prof``;
    each stage's name on the served ``page``), into ``trace`` if given."""
    from episurf_viz.run.scene_run import estimate_scene
    from episurf_viz.run.threads import apply_threads

    print(apply_threads(args.threads))
    bar, say = _stage_bar("estimating")
    if page is not None:
        show_bar = say

        def say(stage: str) -> None:
            page.stage(stage)
            show_bar(stage)

    if prof is not None:
        show = say

        def say(stage: str) -> None:  # the time up to a stage's start goes to the one before
            prof.mark(prof_stage[0])
            prof_stage[0] = stage
            show(stage)

        prof_stage = ["run set-up"]
    try:
        command = _scene_command(args, inputs)
        sr = estimate_scene(inputs, progress=say, command=command, cache=cache, trace=trace)
    finally:
        bar.close()
    if prof is not None:
        prof.mark(prof_stage[0])  # the last stage, with the result and its GT diagnostics
    return sr


def _estimate_recorded(
    args: argparse.Namespace,
    inputs,
    notes: list[str],
    prof: _Profile | None,
    cache: RunCache,
    recording: LiveRecording,
    page: LivePage | None = None,
):
    """The estimate with its recording written stage by stage beside it (and each live view
    on the served ``page``), then the summary printed and the recording finished. Ctrl+C or
    SIGTERM during the estimate removes the recording; a failed stage finishes it with the
    stages done and re-raises; Ctrl+C after the estimate still finishes it."""
    from episurf_viz.run.live import LiveFeed, LiveTrace

    trace = LiveTrace(draws_wanted=inputs.request.draws)
    sinks = [recording.update] if page is None else [page.show_run, recording.update]
    feed = LiveFeed(inputs, trace, _scene_command(args, inputs), sinks)
    progress = None if page is None else page.progress
    try:
        sr = _estimate_scene(args, inputs, prof, progress, cache, trace)
    except KeyboardInterrupt:  # (and SIGTERM): stopped by the user, nothing is left
        feed.close(wait=False)
        recording.discard()
        raise
    except Exception:
        feed.close()
        recording.close()
        raise
    try:
        feed.close()
        _print_summary(args, sr, notes)
        if prof is not None:
            prof.mark("summary")
        recording.update(sr)
    finally:
        recording.close()
    return sr


def _serve_live(args: argparse.Namespace, prof: _Profile | None) -> int:
    """``scene`` without ``--no-serve``: both pages served first (their addresses printed at
    once; nothing but viser imported for them), then the inputs read and checked (bad ones:
    the pages stop, one line, exit 2) and the crops shown, each stage shown in both as it
    ends (the viser page, :mod:`episurf_viz.viser.live`; the rerun viewer, streamed by
    :class:`episurf_viz.rerun.LiveRecording`, which writes ``--save`` or a temporary file
    as it goes), then the finished run with its Re-run actions until Ctrl+C. An error in a
    stage is shown on the page and printed; the pages stay up with the stages done until
    Ctrl+C (exit 1; 2 for bad input). A temporary recording is removed at the end."""
    import tempfile

    from episurf_viz.rerun import free_port, serve_live
    from episurf_viz.viser.progress import ProgressPage

    temp_dir: Path | None = None
    rrd = args.save
    if rrd is None:  # a recording only for serving: removed when the command ends
        temp_dir = Path(tempfile.mkdtemp(prefix="episurf-viz-"))
        rrd = temp_dir / f"scene_{args.scene_id}.rrd"
    served = _Served()
    try:
        served.viewer = serve_live(port=args.rerun_port, wait=False)  # starts beside the page
        served.start = ProgressPage(port=args.port or free_port())
        print(f"viser debugger:     {served.start.url}")
        served.viewer.wait_ready()
        print(f"rerun web viewer:   {served.viewer.url}")
        if prof is not None:
            prof.mark("pages")
        return _estimate_live(args, prof, served, rrd, print_path=temp_dir is None)
    finally:
        served.stop()
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)


@dataclass
class _Served:
    """What a serving ``scene`` has started, stopped together at its end."""

    start: ProgressPage | None = None
    viewer: RerunServer | None = None
    page: LivePage | None = None
    recording: LiveRecording | None = None

    def stop(self) -> None:
        if self.recording is not None:
            self.recording.close()
        if self.page is not None:
            self.page.stop()
        elif self.start is not None:
            self.start.stop()
        if self.viewer is not None:
            self.viewer.stop()


def _estimate_live(
    args: argparse.Namespace, prof: _Profile | None, served: _Served, rrd: Path, print_path: bool
) -> int:
    """The served run, once both pages answer (:func:`_serve_live`): inputs, crops on the
    page, the estimate fed stage by stage to both viewers, the finished run, Ctrl+C."""
    from episurf_viz.rerun import LiveRecording
    from episurf_viz.run.actions import scene_actions
    from episurf_viz.run.scene_run import RunCache
    from episurf_viz.viser.live import LivePage

    start = served.start
    cache = RunCache()  # the dataset, model, its outputs and keys, for the re-runs
    request = SceneRequest.from_args(args)
    inputs, notes = _prepare_scene_inputs(request, args.threads, cache)
    if prof is not None:
        prof.mark("input checks")
    start.show_inputs(inputs)
    page = served.page = LivePage(start)
    recording = served.recording = LiveRecording(
        rrd, grpc_url=served.viewer.grpc_url, force=args.force
    )
    try:
        sr = _estimate_recorded(args, inputs, notes, prof, cache, recording, page)
    except Exception as e:
        start.fail(" ".join(str(e).split()) or type(e).__name__)
        print(f"episurf-viz: error: {start.error}", file=sys.stderr)
        print("the pages show the stages done; press Ctrl+C to stop")
        _wait(start)
        return 2 if isinstance(e, DataError) else 1
    if print_path:
        print(f"recording: {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
    if prof is not None:
        prof.mark("recording (view model, rerun log, file)")
    # the Re-run folder re-runs GT instances; a detection's run has none
    page.finish(sr, scene_actions(sr, cache) if sr.detection is None else None)
    if prof is not None:
        prof.mark("debugger")
        print(prof.line(page.shown_at))
    print("press Ctrl+C to stop")
    _wait(page)
    return 0


def _wait(page) -> None:
    """Serve until Ctrl+C (or SIGTERM, which ``main`` turns into it)."""
    try:
        page.wait()
    except KeyboardInterrupt:
        pass
