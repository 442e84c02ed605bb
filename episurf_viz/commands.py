"""What each ``episurf-viz`` subcommand does (``cli.py`` parses the options and dispatches
here; ``eval`` and ``train`` live in ``eval/command.py`` and ``train.py``)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from core.errors import DataError
from episurf_viz import checks
from episurf_viz.paths import sample_scenes_path

if TYPE_CHECKING:
    from core.config import EstimatorConfig


def _open_dataset(args: argparse.Namespace):
    from core.data.bop import BopDataset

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
    from core.data.groups import linked_instances, scene_groups

    ds = _open_dataset(args)
    objects = ds.objects  # every problem with the files is reported before anything is printed
    scenes = [args.scene] if args.scene is not None else []
    for sid in scenes:
        groups = scene_groups(ds, sid, n_views=args.views)
        for g in groups:
            linked_instances(ds, g)
    detections = None
    if args.detections is not None:
        detections = _detection_lines(ds, args.detections, [int(s) for s in scenes])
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
    for line in detections or []:
        print(line)
    return 0


def _detection_lines(ds, path: Path, scenes: list[int]) -> list[str]:
    """``info --detections``' lines (:func:`episurf_viz.detections_command.detection_lines`)
    for ``scenes`` with each detection listed, or for every scene of the file when empty
    (counts only); the file read and checked whole first (a one-line DataError)."""
    from core.data.detections import read_detections
    from episurf_viz.detections_command import detection_lines

    dets = read_detections(path, ds, check_masks=True)
    if scenes and not any(d.scene_id == scenes[0] for d in dets):
        raise DataError(f"--detections {path} has no detections of scene {scenes[0]:06d}")
    shown = scenes or sorted({d.scene_id for d in dets})
    return detection_lines(ds, dets, path, shown, by_object=bool(scenes))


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
        self._last = time.perf_counter()

    def mark(self, part: str) -> None:
        """The time since the previous mark goes to ``part``."""
        now = time.perf_counter()
        self.parts[part] = self.parts.get(part, 0.0) + now - self._last
        self._last = now

    def line(self) -> str:
        wall = sum(self.parts.values())
        return "profile: " + json.dumps(
            {**{k: round(v, 3) for k, v in self.parts.items()}, "wall": round(wall, 3)}
        )


def _seconds_since_process_start() -> float:
    """Wall seconds since this process started (Linux ``/proc``; 0 elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/stat") as f:
            btime = next(int(ln.split()[1]) for ln in f if ln.startswith("btime"))
        return max(0.0, time.time() - (btime + ticks / os.sysconf("SC_CLK_TCK")))
    except (OSError, ValueError, IndexError, StopIteration):
        return 0.0


def cmd_scene(args: argparse.Namespace) -> int:
    """Run the estimator on one instance and record / serve every stage."""
    prof = _Profile() if args.profile else None
    _check_detection_options(args)
    _check_scene_outputs(args)
    inputs, notes = _prepare_scene_inputs(args)
    if prof is not None:
        prof.mark("input checks")
    sr = _estimate_scene(args, inputs, prof)
    from episurf_viz.view.summary import summary_lines

    if sr.detection is not None:
        from episurf_viz.detections_command import detection_summary

        print(detection_summary(sr.detection, args.detections))
    if sr.linked is not None:
        from episurf_viz.linked_run import linked_summary

        print(linked_summary(sr.linked))
    for line in notes + summary_lines(sr):
        print(line)
    return _record_and_serve(args, sr, prof)


def _prepare_scene_inputs(args: argparse.Namespace):
    """``scene``'s inputs and notes to print: a GT instance's or one detection's
    (:func:`episurf_viz.scene_run.prepare_scene`), or, for ``--detections`` without
    ``--detection``, a linked set's (:func:`episurf_viz.linked_run.prepare_linked_scene`, with
    a progress bar over its single-view estimates)."""
    from episurf_viz.scene_run import prepare_scene

    if args.detections is None or args.detection is not None:
        inputs = prepare_scene(
            args.scene_id,
            dataset=args.dataset,
            split=args.split,
            group=args.group,
            obj_id=args.obj_id,
            instance=args.instance,
            model=args.model,
            seed=args.seed,
            device=args.device,
            preset=args.preset,
            detections=args.detections,
            detection=args.detection,
        )
        return inputs, []
    from tqdm import tqdm

    from episurf_viz.threads import apply_threads

    apply_threads(args.threads)  # before the estimates; printed with the run's
    bar = tqdm(total=None, desc="single-view estimates", unit="detection")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        return linked_scene_inputs(args, progress=progress)
    finally:
        bar.close()


def linked_scene_inputs(
    args: argparse.Namespace,
    config: EstimatorConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
):
    """:func:`episurf_viz.linked_run.prepare_linked_scene` for ``scene``'s parsed options
    (``scene --detections FILE`` without ``--detection``); ``config`` in place of
    ``--preset`` (the tests' reduced parameters)."""
    from episurf_viz.linked_run import prepare_linked_scene

    return prepare_linked_scene(
        args.scene_id,
        args.detections,
        dataset=args.dataset,
        split=args.split,
        obj_id=args.obj_id,
        group=args.group,
        link_set=args.link_set,
        model=args.model,
        seed=args.seed,
        device=args.device,
        preset=args.preset,
        config=config,
        progress=progress,
        link_estimates=args.link_estimates,
    )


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


def _scene_command(args: argparse.Namespace, inputs) -> str:
    """The command line recorded with a scene run: this process's ``episurf-viz`` arguments,
    with what was chosen by default named (``--detection K``; a linked set's ``--obj-id``,
    ``--group``, ``--link-set``), so that the recording's command replays the same run."""
    import shlex
    import sys

    argv = ["episurf-viz", *sys.argv[1:]]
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


def _estimate_scene(args: argparse.Namespace, inputs, prof: _Profile | None):
    """The traced estimate of prepared inputs (:class:`episurf_viz.scene_run.SceneInputs`)
    on ``--threads``, with a progress bar of its stages (and each stage's time in ``prof``)."""
    from episurf_viz.scene_run import estimate_scene
    from episurf_viz.threads import apply_threads

    print(apply_threads(args.threads))
    bar, say = _stage_bar("estimating")
    if prof is not None:
        show = say

        def say(stage: str) -> None:  # the time up to a stage's start goes to the one before
            prof.mark(prof_stage[0])
            prof_stage[0] = stage
            show(stage)

        prof_stage = ["run set-up"]
    try:
        sr = estimate_scene(
            inputs, draws=args.draws, progress=say, command=_scene_command(args, inputs)
        )
    finally:
        bar.close()
    if prof is not None:
        prof.mark(prof_stage[0])  # the last stage, with the result and its GT diagnostics
    return sr


def _record_and_serve(args: argparse.Namespace, sr, prof: _Profile | None) -> int:
    """Write the recording of a scene run (``--save``, else a temporary file) and, unless
    ``--no-serve``, serve it in the rerun web viewer beside the viser debugger until Ctrl+C;
    a temporary recording is removed at the end."""
    import tempfile

    from episurf_viz.rerun import free_port, serve_recording, write_recording

    temp_dir: Path | None = None
    rrd = args.save
    if rrd is None:  # a recording only for serving: removed when the command ends
        temp_dir = Path(tempfile.mkdtemp(prefix="episurf-viz-"))
        rrd = temp_dir / f"scene_{sr.scene_id:06d}.rrd"
    try:
        if prof is not None:
            prof.mark("summary")
        write_recording(sr, rrd, force=args.force)
        print(f"recording: {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
        if prof is not None:
            prof.mark("recording (view model, rerun log, file)")
            print(prof.line())
        if args.no_serve:
            temp_dir = None  # the printed recording is this command's result: kept
            return 0

        from episurf_viz.scene_actions import scene_actions
        from episurf_viz.viser import ViserDebugger

        viewer = serve_recording(rrd, port=args.rerun_port)
        debugger = None
        try:
            # the Re-run folder re-runs GT instances; a detection's run has none
            actions = scene_actions(sr) if sr.detection is None else None
            debugger = ViserDebugger(sr, port=args.port or free_port(), actions=actions)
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
    from episurf_viz.rerun import check_recording, serve_recording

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
    """Time the estimator's stages on sample scene 000001.

    A preset's parameters (reference by default) and a null trace.
    """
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
        scene=not args.no_scene,
    )
    print(format_report(report))
    if args.json is not None:
        write_json(report, args.json)
        print(f"wrote {args.json}")
    return 0
