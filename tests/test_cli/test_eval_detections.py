"""Eval's detection block: BOP's counting on hand-made records, and its results files."""

from __future__ import annotations

import numpy as np
import pytest

from core.metrics.results_csv import read_results
from episurf_viz.eval.report import format_summary, summarize, write_variant_csvs
from episurf_viz.eval.settings import DETECTION_VARIANTS, EvalSettings
from episurf_viz.paths import sample_scenes_path

SV = "detections_single_view"


def _row(obj: int, score: float, mssd, mspd, vsd, gt_ids, is_target, time=0.5) -> dict:
    return {
        "im_id": 0,
        "obj_id": obj,
        "score": score,
        "cam_T_obj": np.eye(4).tolist(),
        "time": time,
        "gt_ids": gt_ids,
        "is_target": is_target,
        "mssd": mssd,
        "mspd": mspd,
        "vsd": [[v] * 10 for v in vsd],
    }


def _records() -> list[dict]:
    """Image 0 of scene 1: object 1 has GT 0 (a target) and GT 1 (not one: BOP's inst_count
    is 1); two estimates of it, the one scored higher (0.9) 0.15 of the diameter from the
    target and right on the non-target, the lower one (0.5) right on the target; object 2's
    one estimate 0.07 off; object 4 is detected but is no target there (a false positive).
    Image 1: object 3's target has no detection (a miss)."""
    t1 = ([0, 1], [True, False])
    rows = [
        _row(1, 0.9, [0.15, 0.0], [100.0, 1.0], [1.0, 0.0], *t1),
        _row(1, 0.5, [0.0, 0.5], [1.0, 100.0], [0.0, 1.0], *t1),
        _row(2, 0.8, [0.07], [1.0], [0.22], [2], [True]),
        _row(4, 0.99, [], [], [], [], []),
    ]
    targets0 = [
        {"obj_id": 1, "gt_ids": [0, 1], "is_target": [True, False]},
        {"obj_id": 2, "gt_ids": [2], "is_target": [True]},
    ]
    common = {"kind": "detections", "scene_id": 1, "group_id": 0, "profile": {"crops": 0.1}}
    for r in rows:
        r["image_time"] = 2.0
    img0 = {**common, "set": "000001-0-image0", "im_ids": [0], "targets": targets0}
    img1 = {**common, "set": "000001-0-image1", "im_ids": [1]}
    img1["targets"] = [{"obj_id": 3, "gt_ids": [0], "is_target": [True]}]
    for v in DETECTION_VARIANTS[:2]:
        img0[v], img1[v] = rows, []
    return [img0, img1]


@pytest.fixture(scope="module")
def settings() -> EvalSettings:
    root = sample_scenes_path()
    return EvalSettings(
        dataset=str(root),
        split=None,
        model="oracle",
        views=4,
        seed=0,
        diagnostics=False,
        variants=DETECTION_VARIANTS[:2],
        detections=str(root / "detections_simulated.json"),
    )


def test_detection_block_counts_as_bop_by_hand(settings):
    """3 targets. Only object 1's best-scored estimate is evaluated (inst_count 1), and it may
    not take the non-target GT: MSSD 0.15 is below the toolkit's unrounded third threshold
    (0.15000000000000002), so it matches at 8 of 10 thresholds; object 2's estimate (0.07)
    at 9; the miss and the false positive at none: MSSD recall (8 + 9) / 30. MSPD: only
    object 2 (1 px) at all 10: 10 / 30. VSD: object 2's 0.22 at the 6 thresholds from 0.25,
    every tau: 60 / 300."""
    s = summarize(_records(), settings)
    row = s["variants"][SV]
    assert row["n"] == 3
    assert row["AR_MSSD"] == pytest.approx(17 / 30)
    assert row["AR_MSPD"] == pytest.approx(10 / 30)
    assert row["AR_VSD"] == pytest.approx(60 / 300)
    assert row["AR"] == pytest.approx((17 / 30 + 10 / 30 + 60 / 300) / 3)
    assert row["views"] == 1 and row["error_reduction"] == pytest.approx(0.0)
    assert s["per_object"]["3"][SV] == 0.0  # the miss
    assert s["per_object"]["2"][SV] == pytest.approx((0.9 + 1.0 + 0.6) / 3)
    assert s["time_per_crop_s"][SV] == pytest.approx(0.5)
    assert s["detection_groups"] == 2 and s["sets"] == 0
    text = format_summary(s)
    assert "Detections:" in text and "GT:" not in text
    assert "Detections: SurfEmb 0.50 s" in text


def test_detection_rows_results_file_has_every_estimate_with_its_image_time(settings, tmp_path):
    paths = write_variant_csvs(_records(), tmp_path / "res.csv", DETECTION_VARIANTS[:2])
    assert [p.name for p in paths] == [
        "res.detections-single-view.csv",
        "res.detections-single-view-depth.csv",
    ]
    rows = read_results(paths[0])
    assert [(r.obj_id, r.score) for r in rows] == [(1, 0.9), (1, 0.5), (2, 0.8), (4, 0.99)]
    assert all(r.time == 2.0 for r in rows)


def test_a_changed_detections_file_refuses_the_resume(tmp_path):
    """The detections file's contents key the run: the same path with other contents is
    another run, and the partial file of the first is refused naming the difference."""
    from core.errors import DataError
    from episurf_viz.eval.resume import PartialWriter, _load_partial

    det = tmp_path / "dets.json"
    det.write_text(
        '[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [10, 10, 20, 20]}]'
    )
    root = sample_scenes_path()
    kw = dict(dataset=str(root), split=None, model="oracle", views=4, seed=0, diagnostics=False)
    first = EvalSettings(**kw, variants=DETECTION_VARIANTS, detections=str(det))
    writer = PartialWriter(tmp_path / "r.csv.partial.jsonl", first)
    writer.append({"set": "000001-0-image0", "kind": "detections"})
    writer.close()
    assert _load_partial(tmp_path / "r.csv.partial.jsonl", first, [], "advice")[1]
    det.write_text(det.read_text().replace("0.5", "0.6"))
    second = EvalSettings(**kw, variants=DETECTION_VARIANTS, detections=str(det))
    assert second.detections_digest != first.detections_digest and second.key() != first.key()
    with pytest.raises(DataError, match="detections file contents"):
        _load_partial(tmp_path / "r.csv.partial.jsonl", second, [], "advice")


def test_detection_rows_need_a_detections_file():
    from core.errors import DataError
    from episurf_viz.eval.settings import GT_VARIANTS, VARIANTS, parse_variants

    assert parse_variants(None) == GT_VARIANTS
    assert parse_variants(None, detections=True) == VARIANTS
    assert parse_variants("detections-single-view,single-view", detections=True) == (
        "single_view",
        SV,
    )
    with pytest.raises(DataError, match="needs --detections FILE"):
        parse_variants("detections-single-view")
