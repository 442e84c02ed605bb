"""View model of stage 6: the refinement trajectory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.trace import Refinement


@dataclass
class RefinementView:
    """The iterates, start first.

    Attributes:
        poses: (I, 4, 4) world_T_obj; ``objective``: (I,) nats per point (higher is better);
        ``pose_err``: (I,) mm or None; ``score_start``, ``score_end``: stage-5 scores of the
        first and last iterate; ``accepted``: whether the last became the estimate.
    """

    poses: np.ndarray
    objective: np.ndarray
    pose_err: np.ndarray | None
    score_start: float
    score_end: float
    accepted: bool

    @property
    def n(self) -> int:
        return len(self.poses)

    def text(self, i: int) -> str:
        """Markdown of iterate ``i``."""
        i = int(np.clip(i, 0, self.n - 1))
        ob = self.objective
        md = [
            f"**iterate {i}** of {self.n - 1}: objective {ob[i]:.4f} nats/point",
            f"start {ob[0]:.4f} → end {ob[-1]:.4f}",
        ]
        verdict = "kept" if self.accepted else "**rejected** (estimate stays at the start pose)"
        md.append(f"pose score {self.score_start:.4f} → {self.score_end:.4f}: refinement {verdict}")
        if self.pose_err is not None:
            md.append(f"pose error {self.pose_err[i]:.2f} mm (start {self.pose_err[0]:.2f} mm)")
        return "  \n".join(md)


def build_refinement(ref: Refinement | None) -> RefinementView | None:
    """The refinement's view model (None without a refinement stage)."""
    if ref is None or len(ref.poses) == 0:
        return None
    return RefinementView(
        poses=np.asarray(ref.poses, dtype=np.float64),
        objective=np.asarray(ref.objective, dtype=np.float64),
        pose_err=ref.pose_err,
        score_start=float(ref.score_start),
        score_end=float(ref.score_end),
        accepted=bool(ref.accepted),
    )
