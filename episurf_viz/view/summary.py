"""View model of the result: the summary lines, the errors and timings table."""

from __future__ import annotations

import numpy as np

from core.trace import Refinement
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.view import style


def summary_lines(sr: SceneRun) -> list[str]:
    """What the run found, in a few lines (printed by ``scene``, shown by both viewers)."""
    res = sr.run.result
    c = sr.crops
    gt = f"GT {c.gt_id}" if c.gt_id >= 0 else "no GT instance"
    lines = [
        f"scene {sr.scene_id:06d} group {sr.group.group_id}: object {c.obj_id} ({gt}) "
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
    ref = sr.trace.get(Refinement)
    if ref is not None:
        lines.append(
            f"refinement: {len(ref.poses) - 1} iterations, pose score {ref.score_start:.3f} -> "
            f"{ref.score_end:.3f}: "
            + ("kept" if ref.accepted else "rejected (the estimate is the unrefined pose)")
        )
    lines.append("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in res.timings.items()))
    return lines


def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}{unit}"


def error_rows(sr: SceneRun) -> list[tuple[str, str, str | None]]:
    """(name, refined, unrefined or None) per error against GT; empty without GT."""
    res = sr.run.result
    e, u = res.errors, res.errors_unrefined
    if e is None:
        return []
    rows = []
    for name, key, unit in (
        ("MSSD", "mssd_mm", " mm"),
        ("MSPD", "mspd_px", " px"),
        ("rotation", "rot_deg", "°"),
        ("translation", "trans_mm", " mm"),
    ):
        cell = _fmt(e.get(key), unit)
        if key == "mssd_mm":
            cell += f" ({100 * e[key] / sr.diameter:.2f} % of diam.)"
        rows.append((name, cell, None if u is None else _fmt(u.get(key), unit)))
    return rows


def result_markdown(sr: SceneRun) -> str:
    """The errors (refined and unrefined) and the timings, as markdown tables (a line while
    the estimate runs)."""
    if sr.run is None:
        return "the estimate is running: its errors and timings come when it is done"
    res = sr.run.result
    out = [f"method **{res.method}**, score {res.score:.3f}"]
    rows = error_rows(sr)
    if rows:
        two = rows[0][2] is not None
        out += ["| error | refined | unrefined |" if two else "| error | value |"]
        out += ["|---" * (3 if two else 2) + "|"]
        out += [f"| {n} | {a} | {b} |" if two else f"| {n} | {a} |" for n, a, b in rows]
    else:
        out.append("no GT: errors unknown")
    t = res.timings
    out += ["", "| stage | s |", "|---|---|"]
    out += [f"| {k} | {v:.2f} |" for k, v in t.items()]
    out.append(f"| **total** | **{sum(t.values()):.2f}** |")
    return "\n".join(out)


STAGE_TEXT = {
    "detections": "Every detection of the view group on its camera's image plane: green "
    "linked, yellow unlinked, red a false positive (no GT box with IoU >= 0.5), grey another "
    "object; cyan: the set's projected box in a view without a member; orange ghosts: the "
    "members' single-view estimates; white lines: the set's links.",
    "draws": "A u1 draw or a probe: its ray, p(c|u1) on the surface, the epipolar lines with "
    "p(u2|u1,c), the valid u2s, their rays and x's (" + style.err_legend() + "); Layers > "
    "'Triangulated points (all x)' adds every valid x of the run.",
    "triplets": "Cyan: world triangle (x); pink: object triangle (pose @ c); orange ghost: "
    "the triplet's Kabsch pose.",
    "hypotheses": "Orange ghost: the hypothesis at the chosen rank by total score.",
    "refinement": "Purple mesh: the estimate at the chosen refinement iterate.",
    "result": "Blue: estimate; green: GT. Layers > 'Triangulated points (all x)' adds every "
    "valid triangulated x (" + style.err_legend() + ").",
}
