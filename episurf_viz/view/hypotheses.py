"""View model of stage 5: every scored hypothesis, ranked by total score."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.trace import Hypotheses


def hypothesis_order(hyp: Hypotheses) -> np.ndarray:
    """(H,) hypothesis indices by total score, best first (ties: lower index first)."""
    return np.argsort(-np.asarray(hyp.total, dtype=np.float64), kind="stable")


@dataclass
class HypothesesView:
    """The hypotheses in rank order (rank 0 = best total score = core's ``best``).

    Attributes:
        order: (H,) trace index of each rank; ``best``: core's winner (index).
        poses: (H, 4, 4) by rank; ``total``, ``mask``, ``corr``: (H,) by rank (means over
            views); ``pose_err``: (H,) mm by rank or None.
        per_view_mask, per_view_corr, per_view_total: (H, V) by rank: the per-view terms
            ``s_M``, ``s_C`` and their weighted sum.
    """

    order: np.ndarray
    best: int
    poses: np.ndarray
    total: np.ndarray
    mask: np.ndarray
    corr: np.ndarray
    pose_err: np.ndarray | None
    per_view_mask: np.ndarray
    per_view_corr: np.ndarray
    per_view_total: np.ndarray

    @property
    def n(self) -> int:
        return len(self.order)

    def line(self, rank: int) -> str:
        """One plain-text line of the ranking (the rerun text log)."""
        h = int(self.order[rank])
        s = (
            f"rank {rank}: hypothesis {h}{' (winner)' if h == self.best else ''}  total "
            f"{self.total[rank]:.4f}  mask {self.mask[rank]:.4f}  corr {self.corr[rank]:.4f}"
        )
        if self.pose_err is not None:
            s += f"  pose err {self.pose_err[rank]:.2f} mm"
        return s

    def text(self, rank: int, diameter: float) -> str:
        """Markdown of one rank: the totals and the per-view terms table."""
        r = int(np.clip(rank, 0, self.n - 1))
        i = int(self.order[r])
        md = [
            f"**rank {r}** (hypothesis {i}{', the winner' if i == self.best else ''})",
            f"mask {self.mask[r]:.3f} · corr {self.corr[r]:.3f} · total **{self.total[r]:.3f}**",
        ]
        md.append("| view | s_M (nats) | s_C (nats) | s_M/log 2 + s_C/log N |")
        md.append("|---|---|---|---|")
        for v in range(self.per_view_mask.shape[1]):
            md.append(
                f"| {v} | {self.per_view_mask[r, v]:.3f} | {self.per_view_corr[r, v]:.3f} | "
                f"{self.per_view_total[r, v]:.3f} |"
            )
        if self.pose_err is not None:
            e = self.pose_err[r]
            md.append(f"pose error {e:.1f} mm ({100 * e / diameter:.1f} %)")
        return "  \n".join(md)


def build_hypotheses(hyp: Hypotheses | None) -> HypothesesView | None:
    """The hypotheses' view model (None without a scoring stage)."""
    if hyp is None or len(hyp.total) == 0:
        return None
    o = hypothesis_order(hyp)
    return HypothesesView(
        order=o,
        best=int(hyp.best),
        poses=np.asarray(hyp.poses, dtype=np.float64)[o],
        total=np.asarray(hyp.total, dtype=np.float64)[o],
        mask=np.asarray(hyp.mask_score, dtype=np.float64)[o],
        corr=np.asarray(hyp.corr_score, dtype=np.float64)[o],
        pose_err=None if hyp.pose_err is None else np.asarray(hyp.pose_err)[o],
        per_view_mask=np.asarray(hyp.per_view_mask)[o],
        per_view_corr=np.asarray(hyp.per_view_corr)[o],
        per_view_total=np.asarray(hyp.per_view_total)[o],
    )
