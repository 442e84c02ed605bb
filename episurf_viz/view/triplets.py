"""View model of stage 4: the best triplets (by SNR) and their Kabsch poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.trace import Correspondences, Triplets


@dataclass
class TripletView:
    """One triplet, by rank (0 = highest SNR).

    Attributes:
        rank; ``snr``; ``pose``: (4, 4) world_T_obj of its Kabsch fit.
        x: (3, 3) its triangulated points, world mm; ``c_pose``: (3, 3) its object points
            mapped by ``pose``; ``c_gt``: (3, 3) mapped by the GT pose (or None).
        residuals: (3,) |x - pose c|, mm; ``x_err``: (3,) mm or None; ``pose_err``: mm or None.
    """

    rank: int
    snr: float
    pose: np.ndarray
    x: np.ndarray
    c_pose: np.ndarray
    c_gt: np.ndarray | None
    residuals: np.ndarray
    x_err: np.ndarray | None
    pose_err: float | None

    def text(self, n: int, n_drawn: int, diameter: float) -> str:
        md = [f"**triplet {self.rank}** of {n} best (of {n_drawn} drawn): SNR {self.snr:.3g}"]
        if self.pose_err is not None:
            md.append(
                f"Kabsch pose error {self.pose_err:.1f} mm "
                f"({100 * self.pose_err / diameter:.1f} % of diam.)"
            )
        md.append("residuals |x − T c| (mm): " + ", ".join(f"{r:.1f}" for r in self.residuals))
        if self.x_err is not None:
            md.append("x errors (mm): " + ", ".join(f"{e:.1f}" for e in self.x_err))
        return "  \n".join(md)


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


@dataclass
class TripletsView:
    """Every traced triplet (``Triplets`` keeps the best ones, best first).

    Attributes:
        n: how many; ``n_drawn``: drawn in all; ``poses``: (n, 4, 4); ``snr``: (n,);
        ``pose_err``: (n,) mm or None; ``x``, ``c_pose``: (n, 3, 3); ``c_gt``: (n, 3, 3) or
        None; ``x_err``: (n, 3) or None.
    """

    n: int
    n_drawn: int
    poses: np.ndarray
    snr: np.ndarray
    pose_err: np.ndarray | None
    x: np.ndarray
    c_pose: np.ndarray
    c_gt: np.ndarray | None
    x_err: np.ndarray | None

    def at(self, rank: int) -> TripletView:
        t = int(np.clip(rank, 0, self.n - 1))
        return TripletView(
            rank=t,
            snr=float(self.snr[t]),
            pose=self.poses[t],
            x=self.x[t],
            c_pose=self.c_pose[t],
            c_gt=None if self.c_gt is None else self.c_gt[t],
            residuals=np.linalg.norm(self.x[t] - self.c_pose[t], axis=1),
            x_err=None if self.x_err is None else self.x_err[t],
            pose_err=None if self.pose_err is None else float(self.pose_err[t]),
        )


def build_triplets(
    tr: Triplets | None, corr: Correspondences | None, gt_pose: np.ndarray | None
) -> TripletsView | None:
    """The triplets' view model (None without a triplet stage)."""
    if tr is None or corr is None or len(tr.snr) == 0:
        return None
    idx = tr.idx
    x = corr.x[idx].astype(np.float64)  # (n, 3, 3)
    c = corr.c[idx].astype(np.float64)
    R, t = tr.poses[:, :3, :3], tr.poses[:, :3, 3]
    c_pose = np.einsum("nij,nkj->nki", R, c) + t[:, None]
    return TripletsView(
        n=len(tr.snr),
        n_drawn=int(tr.n_drawn),
        poses=np.asarray(tr.poses, dtype=np.float64),
        snr=np.asarray(tr.snr, dtype=np.float64),
        pose_err=tr.pose_err,
        x=x,
        c_pose=c_pose,
        c_gt=None if gt_pose is None else _apply(gt_pose, c.reshape(-1, 3)).reshape(c.shape),
        x_err=None if corr.x_err is None else corr.x_err[idx],
    )
