"""Resuming a run: the partial file (``<out>.partial.jsonl``, one finished set per line, keyed
by the run's settings and code), what differs when it is refused, and the plan of a run (the
sets, those already finished, the files it writes)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from core.data.bop import BopDataset
from core.data.detections import read_detections
from core.data.groups import LinkedInstance
from core.errors import DataError
from episurf_viz.eval.report import variant_paths
from episurf_viz.eval.sets import (
    Unit,
    detection_units,
    list_sets,
    set_id,
    ungrouped_detections_note,
)
from episurf_viz.eval.settings import DETECTION_VARIANTS, VARIANTS, EvalSettings, code_fingerprint

PARTIAL_FORMAT = "episurf-viz-eval-partial"
_SHOWN_SETTINGS = {
    "dataset": "dataset",
    "split": "split",
    "model": "model",
    "model_digest": "model file contents",
    "views": "views",
    "seed": "seed",
    "diagnostics": "diagnostics",
    "config": "estimator parameters",
    "variants": "rows",
    "detections": "detections",
    "detections_digest": "detections file contents",
    "link_estimates": "linked estimates",
}


def partial_path(out_csv: Path) -> Path:
    """Where finished sets of a run writing ``out_csv`` are kept: ``<out>.partial.jsonl``."""
    return out_csv.with_name(out_csv.name + ".partial.jsonl")


def _about(settings: EvalSettings) -> dict[str, Any]:
    """The settings as a partial file's lines describe them: every field, and what the code
    fingerprint is made of (to name what differs when a resume is refused)."""
    return {**asdict(settings), "code_about": code_fingerprint()[1]}


def _code_differences(old: Any, new: dict[str, Any]) -> str:
    """What differs between two :func:`code_fingerprint` descriptions, in a few words."""
    if not isinstance(old, dict):
        return "not recorded: written by an older episurf-viz"
    parts = []
    if old.get("version") != new["version"]:
        parts.append(f"version {old.get('version')}, now {new['version']}")
    of, nf = old.get("files") or {}, new["files"]
    changed = sorted(f for f in set(of) | set(nf) if of.get(f) != nf.get(f))
    if changed:
        how = {
            f: "added" if f not in of else "removed" if f not in nf else "changed" for f in changed
        }
        shown = ", ".join(f"{f} {how[f]}" for f in changed[:3])
        parts.append(shown + (f" and {len(changed) - 3} more files" if len(changed) > 3 else ""))
    op, npk = old.get("packages") or {}, new["packages"]
    for name in sorted(set(op) | set(npk)):
        if op.get(name) != npk.get(name):
            parts.append(f"{name} {op.get(name)}, now {npk.get(name)}")
    return "; ".join(parts) or "another code fingerprint"


def _differences(old: dict[str, Any], new: dict[str, Any]) -> tuple[str, str]:
    """``(kind, what)``: ``kind`` is ``code``, ``settings`` or ``settings and code``; ``what``
    names each difference."""
    diffs = []
    for k, name in _SHOWN_SETTINGS.items():
        if old.get(k) != new.get(k) and not (k == "variants" and k not in old):
            if k == "config":
                try:
                    a, b = json.loads(old.get(k) or "{}"), json.loads(new[k])
                    changed = sorted(f for f in set(a) | set(b) if a.get(f) != b.get(f))
                    diffs.append(f"{name} ({', '.join(changed[:4])})")
                except (TypeError, ValueError):
                    diffs.append(name)
            elif k == "variants":
                diffs.append(f"{name} {','.join(old[k] or [])}, now {','.join(new[k])}")
            else:
                diffs.append(f"{name} {old.get(k)!r}, now {new.get(k)!r}")
    code = old.get("code") != new.get("code")
    if code:
        diffs.append("code: " + _code_differences(old.get("code_about"), new["code_about"]))
    if not diffs:
        return "settings", "unknown settings"
    kind = "settings and code" if code and len(diffs) > 1 else "code" if code else "settings"
    return kind, "; ".join(diffs)


def _load_partial(
    path: Path, settings: EvalSettings, sets: list[Unit], advice: str
) -> tuple[dict[str, dict], bool]:
    """The finished sets of ``path`` (by set id) if it was written with ``settings`` and the
    same code, and whether it holds any result. Every line is one finished set with the
    settings' key (and, to name what differs, the settings and the code's description).

    DataError (one line, ending with ``advice``) if it holds results of other settings or
    other code, of another layout of the sets (same set id, other object or views: the
    dataset changed) or is not a partial-results file at all. Lines cut by an interruption
    are skipped.
    """
    done: dict[str, dict] = {}
    same_run = False
    if not path.exists():
        return done, same_run
    if not path.is_file():
        raise DataError(f"{path} is not a file (it keeps the finished sets of an eval run)")
    key, mine = settings.key(), json.loads(json.dumps(_about(settings)))  # as read back
    by_id = {set_id(s): s for s in sets}
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: unreadable partial results ({e}); {advice}") from None
    for n, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interruption
        if not isinstance(rec, dict):
            raise DataError(f"{path} line {n}: not an eval partial-results line; {advice}")
        if rec.get("settings") != key or not isinstance(rec.get("result"), dict):
            about = rec.get("about") if rec.get("format") == PARTIAL_FORMAT else None
            if isinstance(about, dict):
                kind, what = _differences(about, mine)
            else:
                kind, what = "settings", "or an older version"
            raise DataError(f"{path} holds results of a run with other {kind} ({what}); {advice}")
        result = rec["result"]
        inst = by_id.get(result.get("set"))
        if isinstance(inst, LinkedInstance) and (
            result.get("obj_id") != inst.obj_id or result.get("im_ids") != list(inst.im_ids)
        ):
            raise DataError(
                f"{path}: set {result.get('set')} was object {result.get('obj_id')} in images "
                f"{result.get('im_ids')}, now object {inst.obj_id} in {list(inst.im_ids)} "
                f"(the dataset changed); {advice}"
            )
        done[result["set"]] = result
        same_run = True
    return done, same_run


class PartialWriter:
    """Appends finished sets to a run's partial file (``path``; None: nothing is kept), one
    line each in the format :func:`_load_partial` reads: the file is opened at the first set
    and flushed after every one, so an interruption loses at most the line being written."""

    def __init__(self, path: Path | None, settings: EvalSettings) -> None:
        self.path = path
        self._key, self._about = settings.key(), _about(settings)
        self._file: TextIO | None = None

    def append(self, result: dict[str, Any]) -> None:
        """One finished set's record (:meth:`episurf_viz.eval.sets.SetEvaluator.run`'s result)."""
        if self.path is None:
            return
        if self._file is None:
            self._file = open(self.path, "a")  # noqa: SIM115 (closed by close())
        line = {
            "format": PARTIAL_FORMAT,
            "settings": self._key,
            "about": self._about,
            "result": result,
        }
        self._file.write(json.dumps(line) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


@dataclass
class EvalPlan:
    """What a run will do, checked before any estimate: the sets, those already finished
    (resumed from the partial file) and the files it writes.

    ``out_csv`` None: no results files and no partial file (the table is only printed).
    ``fresh``: the partial file is discarded when the run starts (``--fresh`` / ``--force``).
    ``resumes``: the partial file holds sets of these settings and this code (it is this
    run's own, so its results files may be replaced); ``resumed``: how many of ``sets``.
    ``notes``: lines to print before the run (detections no row can count).
    """

    sets: list[Unit]
    done: dict[str, dict]
    out_csv: Path | None
    partial: Path | None
    resumes: bool
    variants: tuple[str, ...] = VARIANTS
    fresh: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def resumed(self) -> int:
        return sum(set_id(s) in self.done for s in self.sets)

    def outputs(self) -> list[tuple[Path, str]]:
        """(path, option) of every results file the run writes."""
        if self.out_csv is None:
            return []
        paths = variant_paths(self.out_csv)
        return [(paths[v], "--out") for v in VARIANTS if v in self.variants]

    def start_line(self) -> str | None:
        """The line that says, before any work, where the run's sets come from: resumed from
        the partial file, or the partial file discarded; None when neither."""
        if self.partial is None:
            return None
        if self.resumes:
            return (
                f"resuming: {self.resumed} of {len(self.sets)} sets from {self.partial} (the "
                f"same settings and code), {len(self.sets) - self.resumed} to compute; --fresh "
                "starts over"
            )
        if self.fresh and self.partial.exists():
            return f"starting over: {self.partial} (an earlier run's finished sets) is discarded"
        return None


def plan_eval(
    settings: EvalSettings,
    scenes: list[int] | None,
    out_csv: Path | None,
    limit: int | None = None,
    fresh: bool = False,
) -> EvalPlan:
    """List the sets (the instance sets, then with ``settings.detections`` the images of their
    view groups, :func:`~episurf_viz.eval.sets.detection_units`) and check the partial file
    (see :func:`_load_partial`); ``fresh`` starts
    over (the partial file's results are ignored and the file removed when the run starts).
    ``out_csv`` None: nothing is written and nothing resumed."""
    if limit is not None and limit < 1:
        raise DataError(f"--limit {limit}: expected at least 1 instance set")
    ds = BopDataset(settings.dataset, split=settings.split)
    sets: list[Unit] = list_sets(ds, scenes, settings.views)
    if limit is not None:
        sets = sets[:limit]
    if not sets:
        raise DataError("nothing to evaluate: no visible instance in the chosen scenes")
    notes = []
    if settings.detections:
        detections = read_detections(settings.detections, ds)
        note = ungrouped_detections_note(ds, detections, settings.views, settings.detections)
        notes = [note] if note else []
        units = detection_units(ds, detections, sets, settings.views)
        if not set(settings.variants) & set(DETECTION_VARIANTS):
            units = []
        if not set(settings.variants) - set(DETECTION_VARIANTS):
            sets = []  # only detection rows: the instance sets give none
        sets = [*sets, *units]
    if out_csv is None:
        plan = EvalPlan(sets, {}, None, None, resumes=False, variants=settings.variants)
        plan.notes = notes
        return plan
    partial = partial_path(out_csv)
    plan = EvalPlan(sets, {}, out_csv, partial, False, variants=settings.variants, fresh=fresh)
    plan.notes = notes
    if not fresh:
        existing = [p for p, _ in plan.outputs() if p.exists()]
        advice = (
            f"pass --force to discard them and replace {existing[0]}, or choose another --out"
            if existing
            else "pass --fresh to discard them and start over, or choose another --out"
        )
        plan.done, plan.resumes = _load_partial(partial, settings, sets, advice)
    return plan


def finish_partial(plan: EvalPlan, summary: dict[str, Any]) -> str | None:
    """After a run and every file it writes: remove the partial file if every set finished
    (the run is complete), keep it if some failed. Returns the line that says it is kept
    (None otherwise)."""
    if plan.partial is None or not plan.partial.exists():
        return None
    if summary["failed"]:
        return (
            f"kept {plan.partial}: {len(summary['failed'])} set(s) failed; the same command "
            "resumes and tries them again (--fresh starts over)"
        )
    plan.partial.unlink()
    return None
