"""BOP recalls and average recalls (BOP 2019-2023 semantics).

Per (scene, image, object), estimates are taken in descending score order and
each is matched greedily to the not yet matched GT instance of that object with
the smallest error strictly below the threshold; a GT is matched at most once.
Recall = matched targets / all targets; AR_X = mean recall over X's thresholds
(VSD: 10 taus x 10 thresholds), AR = mean of AR_VSD, AR_MSSD and AR_MSPD.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MSSD_THRESHOLDS = np.round(np.arange(0.05, 0.51, 0.05), 2)  # x object diameter
MSPD_THRESHOLDS = np.arange(5.0, 51.0, 5.0)  # px, at an image width of 640
VSD_TAUS = np.round(np.arange(0.05, 0.51, 0.05), 2)  # x object diameter
VSD_THRESHOLDS = np.round(np.arange(0.05, 0.51, 0.05), 2)
VSD_DELTA_TLESS = 15.0  # mm


@dataclass
class ImageObjectErrors:
    """Errors of the estimates of one object in one image against its GT instances.

    Attributes:
        key: (scene_id, im_id, obj_id).
        scores: (E,) estimate scores.
        gt_ids: (G,) GT indices of the object's instances in the image.
        is_target: (G,) bool, the GT counts as a target (BOP'19: visib_fract >= 0.1).
        mssd: (E, G) MSSD relative to the diameter; ``mspd``: (E, G) px at width 640;
        vsd: (E, G, T) VSD per tau (NaN-free; 1.0 = worst).
    """

    key: tuple[int, int, int]
    scores: np.ndarray
    gt_ids: np.ndarray
    is_target: np.ndarray
    mssd: np.ndarray
    mspd: np.ndarray
    vsd: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))


def match_count(scores: np.ndarray, err: np.ndarray, is_target: np.ndarray, th: float) -> int:
    """Targets matched by greedy matching with errors (E, G) strictly below ``th``."""
    matched = np.zeros(err.shape[1], dtype=bool)
    for e in np.argsort(-scores, kind="stable"):
        cand = np.where(~matched & (err[e] < th), err[e], np.inf)
        g = int(np.argmin(cand)) if len(cand) else -1
        if g >= 0 and np.isfinite(cand[g]):
            matched[g] = True
    return int((matched & is_target).sum())


def match_counts(
    scores: np.ndarray, err: np.ndarray, is_target: np.ndarray, thresholds: np.ndarray
) -> np.ndarray:
    """:func:`match_count` at each of ``thresholds`` (T,): (T,) int. One estimate (the usual
    case: one pose per image and object) matches the first GT of its smallest error, where
    that error is below the threshold, so all thresholds take one comparison."""
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if err.shape[0] != 1 or err.shape[1] == 0:
        return np.array([match_count(scores, err, is_target, th) for th in thresholds], int)
    row = np.where(np.isnan(err[0]), np.inf, err[0])  # NaN is never below a threshold
    g = int(np.argmin(row))
    return ((row[g] < thresholds) & bool(is_target[g])).astype(int)


def recalls(items: list[ImageObjectErrors], n_targets: int | None = None) -> dict[str, float]:
    """Per-metric average recalls and AR over a set of images and objects.

    Args:
        items: errors per (image, object).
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
