"""BOP recalls and average recalls, following the BOP toolkit (BOP 2019-2023).

The protocol is the toolkit's ``eval_bop19_pose.py`` (``n_top = -1``, ``visib_gt_min = -1``),
``eval_calc_errors.py``, ``eval_calc_scores.py`` and ``pose_matching.py``:

- Valid GT instances (the targets): per image and target object, the ``inst_count`` most
  visible GT instances of that object (``inst_count`` from ``test_targets_bop19.json``;
  :func:`valid_gt_mask`). Only valid GT instances can take an estimate.
- Top-n cut: per (scene, image, object), only the ``inst_count`` estimates with the highest
  scores are evaluated (``inst_count`` = the item's number of targets); the others, and every
  estimate of an object that is not a target in that image, do not count at all.
- Matching: the evaluated estimates in descending score order (ties in input order), each
  matched greedily to the not yet matched valid GT with the smallest error strictly below the
  threshold (ties: the first GT); a GT is matched at most once.
- Recall = matched targets / all targets (a target without an estimate is a miss at every
  threshold); AR_X = mean recall over X's thresholds (VSD: 10 taus x 10 thresholds), AR =
  mean of AR_VSD, AR_MSSD and AR_MSPD. The thresholds and taus are the toolkit's unrounded
  floats (``np.arange(0.05, 0.51, 0.05)``: its third entry is 0.15000000000000002, so an error
  of exactly 0.15 of the diameter is correct at that threshold).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # x object diameter
MSPD_THRESHOLDS = np.arange(5.0, 51.0, 5.0)  # px, at an image width of 640
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # x object diameter
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
VSD_DELTA_TLESS = 15.0  # mm


@dataclass
class ImageObjectErrors:
    """Errors of the estimates of one object in one image against its GT instances.

    Attributes:
        key: (scene_id, im_id, obj_id).
        scores: (E,) estimate scores (E may be 0: targets without estimates).
        gt_ids: (G,) GT indices of the object's instances in the image.
        is_target: (G,) bool, the GT is valid (a target: :func:`valid_gt_mask`); the number
            of targets is also the item's ``inst_count``, the number of estimates evaluated.
        mssd: (E, G) MSSD relative to the diameter; ``mspd``: (E, G) px at width 640;
        vsd: (E, G, T) VSD per tau (1.0 = worst).
    """

    key: tuple[int, int, int]
    scores: np.ndarray
    gt_ids: np.ndarray
    is_target: np.ndarray
    mssd: np.ndarray
    mspd: np.ndarray
    vsd: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))


def valid_gt_mask(
    obj_ids: Sequence[int], visib_fracts: Sequence[float], inst_counts: Mapping[int, int]
) -> np.ndarray:
    """The toolkit's valid GT instances of one image (``eval_calc_scores.py`` with
    ``visib_gt_min = -1``): per object, its ``inst_counts[obj_id]`` most visible instances
    (descending ``visib_fract``, ties in GT order).

    Args:
        obj_ids: (G,) object id of each GT instance of the image, in GT order.
        visib_fracts: (G,) their visible fractions.
        inst_counts: {obj_id: inst_count} of the image's targets (objects not in it have none).

    Returns:
        (G,) bool.
    """
    left = {int(k): int(v) for k, v in inst_counts.items()}
    valid = np.zeros(len(obj_ids), dtype=bool)
    for g in np.argsort(-np.asarray(visib_fracts, dtype=np.float64), kind="stable"):
        obj = int(obj_ids[g])
        if left.get(obj, 0) > 0:
            valid[g] = True
            left[obj] -= 1
    return valid


def evaluated(scores: np.ndarray, is_target: np.ndarray) -> np.ndarray:
    """Indices of the estimates the toolkit evaluates, in matching order: the ``inst_count``
    (= number of targets) highest scores, descending, ties in input order."""
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    return order[: int(np.count_nonzero(is_target))]


def match_count(scores: np.ndarray, err: np.ndarray, is_target: np.ndarray, th: float) -> int:
    """Targets matched by the toolkit's greedy matching with errors (E, G) strictly below
    ``th`` (the top-n cut, then valid GT only; see the module doc)."""
    valid = np.asarray(is_target, dtype=bool)
    matched = np.zeros(err.shape[1], dtype=bool)
    for e in evaluated(scores, valid):
        cand = np.where(valid & ~matched & (err[e] < th), err[e], np.inf)
        if len(cand) and np.isfinite(cand.min()):
            matched[int(np.argmin(cand))] = True
    return int(matched.sum())


def match_counts(
    scores: np.ndarray, err: np.ndarray, is_target: np.ndarray, thresholds: np.ndarray
) -> np.ndarray:
    """:func:`match_count` at each of ``thresholds`` (T,): (T,) int. One estimate (the usual
    case: one pose per image and object) matches the valid GT of its smallest error (the first
    of equal ones) where that error is below the threshold, so all thresholds take one
    comparison."""
    thresholds = np.asarray(thresholds, dtype=np.float64)
    valid = np.asarray(is_target, dtype=bool)
    if err.shape[0] != 1 or not valid.any():
        return np.array([match_count(scores, err, valid, th) for th in thresholds], int)
    row = np.where(valid & ~np.isnan(err[0]), err[0], np.inf)  # NaN is never below a threshold
    return (row.min() < thresholds).astype(int)


def recalls(items: list[ImageObjectErrors], n_targets: int | None = None) -> dict[str, float]:
    """Per-metric average recalls and AR over a set of images and objects.

    Args:
        items: errors per (image, object); an item may have no estimates (its targets are
            misses).
        n_targets: the number of targets (default: those listed in ``items``).

    Returns:
        {"AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "n"} plus per-threshold recalls under
        "recall_mssd" / "recall_mspd" (lists) and "recall_vsd" (taus x thresholds).
    """
    n = int(n_targets if n_targets is not None else sum(int(i.is_target.sum()) for i in items))
    if n == 0:
        return {"AR": 0.0, "AR_VSD": 0.0, "AR_MSSD": 0.0, "AR_MSPD": 0.0, "n": 0}

    def recall(errors: list[np.ndarray], thresholds: np.ndarray) -> list[float]:
        """Recall at each threshold, from each item's errors (E, G)."""
        counts = np.zeros(len(thresholds), dtype=np.int64)
        for i, e in zip(items, errors, strict=True):
            counts += match_counts(i.scores, e, i.is_target, thresholds)
        return [int(c) / n for c in counts]

    r_mssd = recall([i.mssd for i in items], MSSD_THRESHOLDS)
    r_mspd = recall([i.mspd for i in items], MSPD_THRESHOLDS)
    r_vsd = [recall([i.vsd[:, :, t] for i in items], VSD_THRESHOLDS) for t in range(len(VSD_TAUS))]
    ar = {
        "AR_VSD": float(np.mean(r_vsd)),
        "AR_MSSD": float(np.mean(r_mssd)),
        "AR_MSPD": float(np.mean(r_mspd)),
    }
    ar["AR"] = float(np.mean(list(ar.values())))
    return {**ar, "n": n, "recall_mssd": r_mssd, "recall_mspd": r_mspd, "recall_vsd": r_vsd}
