"""rerun: the run's description (summary, config, properties) and its result."""

from __future__ import annotations

import json

import rerun as rr

from core.trace import Result
from episurf_viz.rerun import entities
from episurf_viz.view import RunView, style
from episurf_viz.view.summary import result_markdown, summary_lines


def summary_markdown(vm: RunView) -> str:
    """The ``info/summary`` document: command, versions, the summary lines, the errors and
    timings table the viser debugger shows too, what each timeline shows."""
    sr = vm.sr
    out = [
        "# EpiSurfEmb run",
        f"**command:** `{sr.command}`  ",
        f"**preset:** {sr.preset}  **seed:** {sr.config.seed}  **version:** {sr.version}  ",
        "**packages:** " + ", ".join(f"{k} {v}" for k, v in sr.versions.items()) + "  ",
        "",
        *[f"- {line}" for line in summary_lines(sr)],
        "",
    ]
    out += [result_markdown(sr), ""]
    n_trip = vm.triplets.n if vm.triplets is not None else 0
    out += [
        "## Timelines",
        "- `draw`: one u1 per step: u1, epipolar lines, p(u2|u1), u2s, rays, x's; "
        "p(c|u1) on the surface at the GT pose",
        f"- `triplet`: the best {n_trip} triplets by SNR (triangles of x and c)",
        "- `hypothesis`: all hypotheses ranked by total score (0 = best), ghost mesh",
        "- `refine_iter`: the refinement trajectory",
        "",
        "Green mesh: GT pose; blue mesh: estimate; orange: triplet / hypothesis ghost; "
        "purple: refinement iterate. " + style.err_legend() + ".",
    ]
    return "\n".join(out)


def log_info(rec: rr.RecordingStream, vm: RunView) -> None:
    """Recording name, the ``episurf`` property, the summary and config documents."""
    sr = vm.sr
    cfg = sr.config.to_dict()
    rec.send_recording_name(
        f"scene {sr.scene_id:06d} group {sr.group.group_id} obj {sr.crops.obj_id}"
    )
    rec.send_property(
        "episurf",
        rr.AnyValues(
            command=sr.command,
            preset=sr.preset,
            seed=int(sr.config.seed),
            version=str(sr.version),
            versions=json.dumps(sr.versions, sort_keys=True),
            config=json.dumps(cfg, sort_keys=True),
        ),
    )
    summary = rr.TextDocument(summary_markdown(vm), media_type="text/markdown")
    rec.log(entities.INFO_SUMMARY, summary, static=True)
    text = "```json\n" + json.dumps(cfg, indent=2, sort_keys=True) + "\n```\n"
    rec.log(entities.INFO_CONFIG, rr.TextDocument(text, media_type="text/markdown"), static=True)
    rec.log(entities.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def log_result(rec: rr.RecordingStream, vm: RunView) -> None:
    """The ``timings`` and ``errors`` properties."""
    sr = vm.sr
    res = sr.trace.get(Result) or sr.run.result
    rec.send_property(
        "timings", rr.AnyValues(**{k: float(v) for k, v in sorted(res.timings.items())})
    )
    if res.errors:
        errs = {k: float(v) for k, v in sorted(res.errors.items())}
        errs["mssd_pct_diameter"] = 100.0 * errs["mssd_mm"] / sr.diameter
        rec.send_property("errors", rr.AnyValues(**errs))
