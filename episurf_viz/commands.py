"""What each ``episurf-viz`` subcommand does (``cli.py`` parses the options and dispatches
here; ``eval`` and ``train`` live in ``eval_command.py`` and ``train.py``)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

from core.errors import DataError
from episurf_viz import checks
from episurf_viz.paths import sample_scenes_path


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


def _check_scene_inputs(args: argparse.Namespace) -> None:
    """What ``scene`` reads, checked before the estimate (and the dataset before torch is
    imported): the dataset's files for the chosen instance (cameras, GT, models info, mesh)
    and the model file (read weights-only). DataError (one line) on the first problem."""
    from core.data.bop import BopDataset
    from core.data.crops import select_instance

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
    import tempfile

    prof = _Profile() if args.profile else None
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
    if prof is not None:
        prof.mark("input checks")
        show = say

        def say(stage: str) -> None:  # the time up to a stage's start goes to the one before
            prof.mark(prof_stage[0])
            prof_stage[0] = stage
            show(stage)

        prof_stage = ["run set-up"]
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
    if prof is not None:
        prof.mark(prof_stage[0])  # the last stage, with the result and its GT diagnostics
    from episurf_viz.view.summary import summary_lines

    for line in summary_lines(sr):
        print(line)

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
            debugger = ViserDebugger(sr, port=args.port or free_port(), actions=scene_actions(sr))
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
        scene=not args.no_scene,
    )
    print(format_report(report))
    if args.json is not None:
        write_json(report, args.json)
        print(f"wrote {args.json}")
    return 0
