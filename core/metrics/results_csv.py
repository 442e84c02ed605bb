"""BOP results files: ``scene_id,im_id,obj_id,score,R,t,time`` (the official evaluator's format).

R is the row-major 3x3 rotation and t the translation (mm) of ``cam_T_obj``,
both space-separated; ``time`` is the same for all rows of an image (or -1).
The BOP file name is ``METHOD_DATASET-test.csv`` with no underscore in METHOD.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import DataError

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclass(frozen=True)
class ResultRow:
    """One estimate: ``cam_T_obj`` (4, 4) mm of object ``obj_id`` in image ``im_id``."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    cam_T_obj: np.ndarray
    time: float = -1.0


def bop_file_name(method: str, dataset: str) -> str:
    """``METHOD_DATASET-test.csv`` (underscores in METHOD become hyphens)."""
    return f"{method.replace('_', '-')}_{dataset}-test.csv"


def write_results(path: Path, rows: list[ResultRow]) -> None:
    """Write rows in the BOP format (the time of an image is the max over its rows)."""
    im_time: dict[tuple[int, int], float] = {}
    for r in rows:
        key = (r.scene_id, r.im_id)
        im_time[key] = max(im_time.get(key, -1.0), r.time)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for r in rows:
            R = " ".join(f"{v:.8f}" for v in r.cam_T_obj[:3, :3].reshape(-1))
            t = " ".join(f"{v:.6f}" for v in r.cam_T_obj[:3, 3])
            w.writerow(
                [
                    r.scene_id,
                    r.im_id,
                    r.obj_id,
                    f"{r.score:.6f}",
                    R,
                    t,
                    f"{im_time[(r.scene_id, r.im_id)]:.4f}",
                ]
            )


def read_results(path: Path) -> list[ResultRow]:
    """Read a BOP results file, with a clear error naming the line for malformed rows."""
    if not path.is_file():
        raise DataError(f"missing results file {path}")
    rows = []
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header != HEADER:
            raise DataError(f"{path}: header must be {','.join(HEADER)}, got {header}")
        for n, rec in enumerate(reader, start=2):
            try:
                sid, im, obj, score, R, t, tm = rec
                T = np.eye(4)
                T[:3, :3] = np.array(R.split(), dtype=np.float64).reshape(3, 3)
                T[:3, 3] = np.array(t.split(), dtype=np.float64).reshape(3)
                rows.append(ResultRow(int(sid), int(im), int(obj), float(score), T, float(tm)))
            except ValueError as e:
                raise DataError(f"{path}: line {n} is not a valid result row ({e})") from None
    return rows
