"""View model of stages 1-3 for one u1 (a draw of the run or a live probe).

p(u2 | u1, c) is shown normalised one way, the way core samples it: for each drawn c, a
softmax of ``EpipolarLine.log_p_u2`` over every raster position of *all* the draw's lines
together (the other views' lines concatenated), so that for each c the values along all
lines sum to 1. ``p_u2_mix`` is their mean over the drawn c's (a Monte-Carlo estimate of
p(u2 | u1), which also sums to 1 over all lines). Both viewers colour a line's points with
the heat map of :func:`.style.heat_levels` taken over all lines of the draw (one maximum),
and leave out the points under its floor (3 decades below that maximum).

Validity of a u2 / x is core's (``Draw.valid`` = ``DrawBatch.valid``); only valid u2s, x's
and rays are shown. Every ray ends :data:`RAY_MARGIN` diameters past the farthest valid x
on it (ray1) or past its own x (a u2's ray).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.trace import Draw
from episurf_viz.view import style
from episurf_viz.view.scene import SceneView

#: rays end this many object diameters beyond the x they lead to.
RAY_MARGIN = 0.25


@dataclass
class LineView:
    """The epipolar line of the draw's u1 in one other view.

    Attributes:
        view: that view; ``segment``: (2, 2) end points (x, y) in crop pixels, or None if the
            line misses the crop; ``pix``: (L, 2) raster positions along it.
        p_u2: (C, L) p(u2 | u1, c) (normalised over all lines of the draw, per c).
        p_u2_mix: (L,) mean over c of ``p_u2``.
    """

    view: int
    segment: np.ndarray | None
    pix: np.ndarray
    p_u2: np.ndarray
    p_u2_mix: np.ndarray


@dataclass
class DrawView:
    """Everything the draws stage shows for one u1.

    Attributes:
        draw: the trace artifact; ``index``: its index (-1: a live probe); ``view``, ``pix``:
            (2,) float u1 in crop pixels; ``label``: "draw k" or "probe".
        p_c: (N,) p(c | u1) over the surface samples; ``p_c_level``: (N,) its heat level in
            [0, 1] (:func:`.style.heat_levels`); ``p_c_colors``: (N, 3) uint8.
        c: (C, 3) drawn object points, mm object frame; ``c_err``: (C,) mm or None;
            ``c_colors``: (C, 3) palette colours (shared by the c's rays).
        lines: one :class:`LineView` per other view (views in order).
        valid: (C, K) bool, core's validity.
        u2_view: (C, K); ``u2_pix``: (C, K, 2) crop pixels.
        x: (C, K, 3) world mm; ``x_err``: (C, K) mm or None; ``x_colors``: (C, K, 3) uint8
            error colours (the one error scale).
        ray1: (2, 3) world segment of u1's ray; ``rays2``: (C, K, 2, 3) of the u2s' rays.
        peak: index of the surface sample where p(c | u1) peaks.
        on_object: whether u1 is on the object by GT (its amodal mask; None without GT).
        peak_err: symmetry-aware distance of the peak sample from u1's GT surface point, mm
            (min over the object's symmetries S of ``|peak - S true|``, as core's ``c_err``);
            None without GT or off the object.
    """

    draw: Draw
    index: int
    view: int
    pix: np.ndarray
    label: str
    p_c: np.ndarray
    p_c_level: np.ndarray
    p_c_colors: np.ndarray
    c: np.ndarray
    c_err: np.ndarray | None
    c_colors: np.ndarray
    lines: list[LineView]
    valid: np.ndarray
    u2_view: np.ndarray
    u2_pix: np.ndarray
    x: np.ndarray
    x_err: np.ndarray | None
    x_colors: np.ndarray
    ray1: np.ndarray
    rays2: np.ndarray
    peak: int
    on_object: bool | None
    peak_err: float | None

    def line_points(self, c: int | None = None) -> tuple[list[int], list[np.ndarray], np.ndarray]:
        """What a viewer draws along the lines: p(u2|u1,c) of drawn c ``c`` (None: the mean
        over c), as (views, per-line kept positions (L_kept, 2), per-line colours
        concatenated (sum L_kept, 3) uint8). Levels and the floor are over all lines."""
        vals = [ln.p_u2_mix if c is None else ln.p_u2[c] for ln in self.lines]
        if not vals:
            return [], [], np.zeros((0, 3), np.uint8)
        level = style.heat_levels(np.concatenate(vals))
        views, pix, cols, start = [], [], [], 0
        for ln, v in zip(self.lines, vals, strict=True):
            lv = level[start : start + len(v)]
            start += len(v)
            keep = lv > 0
            views.append(ln.view)
            pix.append(ln.pix[keep])
            cols.append(style.heat_colors(lv[keep]))
        return views, pix, np.concatenate(cols)

    def first_c_bars(self) -> np.ndarray:
        """(sum L,) p(u2 | u1, c0) along all lines concatenated (views in order)."""
        if not self.lines or self.lines[0].p_u2.shape[0] == 0:
            return np.zeros(1)
        return np.concatenate([ln.p_u2[0] for ln in self.lines])

    def text(self, diameter: float) -> str:
        """The draw in a few markdown lines."""
        what = "live probe" if self.index < 0 else f"draw {self.index} of the run"
        C, K = self.valid.shape
        out = [
            f"**{what}**: view {self.view}, u1 = ({int(self.pix[0])}, {int(self.pix[1])}); "
            f"{int(self.valid.sum())}/{C * K} x triangulated"
        ]
        if self.c_err is not None:
            out.append("c error (mm): " + ", ".join(f"{e:.1f}" for e in self.c_err))
        if self.x_err is not None and self.valid.any():
            e = self.x_err[self.valid]
            good = float((e < style.ERR_YELLOW * diameter).mean() * 100)
            out.append(
                f"x error: median {np.median(e):.1f} mm; {good:.0f} % < "
                f"{100 * style.ERR_YELLOW:.0f} % of diam."
            )
        return "  \n".join(out)

    def probe_text(self, diameter: float) -> str:
        """A probe in markdown: where p(c|u1) peaks, how far that is from the GT surface point
        at u1 (symmetry-aware), then :meth:`text`."""
        lines = [
            f"view {self.view}, u1 = ({int(self.pix[0])}, {int(self.pix[1])}); "
            f"peak p(c|u1) = {self.p_c[self.peak]:.3g} at surface sample {self.peak}"
        ]
        if self.peak_err is not None:
            lines.append(
                f"GT surface point here; the peak is {self.peak_err:.1f} mm from it "
                f"(over the object's symmetries; {100 * self.peak_err / diameter:.1f} % of diam.)"
            )
        elif self.on_object is False:
            lines.append("GT: this pixel is off the object")
        lines.append(self.text(diameter))
        return "  \n".join(lines)


def normalised_u2(log_p: np.ndarray) -> np.ndarray:
    """(C, L) log weights (-inf allowed) -> each row softmax-normalised to sum 1 (a row that
    is all -inf stays all 0)."""
    logp = np.asarray(log_p, dtype=np.float64)
    if logp.size == 0:
        return np.zeros(logp.shape)
    top = np.max(logp, axis=1, keepdims=True)
    ok = np.isfinite(top)
    w = np.exp(logp - np.where(ok, top, 0.0))
    w[~np.broadcast_to(ok, w.shape)] = 0.0
    s = w.sum(axis=1, keepdims=True)
    return np.divide(w, s, out=np.zeros_like(w), where=s > 0)


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)


def surface_point_error(
    scene: SceneView, view: int, pix: np.ndarray, point: np.ndarray
) -> tuple[bool | None, float | None]:
    """(whether crop pixel ``pix`` (x, y) of ``view`` is on the object by GT, the
    symmetry-aware distance in mm of the object point ``point`` (3,) from its GT surface
    point ``true``: min over the object's symmetries S of ``|point - S true|``, core's
    ``c_err``); (None, None) without GT, (False, None) off the object.

    Every transform is tried: for one point that is ~0.25 ms with object 6's 630 transforms,
    where core's batched ``symmetric_point_distance`` takes ~30 ms (it analyses the set's
    structure on each call), too slow for a live probe."""
    cam = scene.cameras[view]
    if cam.gt_coords is None or cam.gt_mask is None:
        return None, None
    x, y = int(pix[0]), int(pix[1])
    if not cam.gt_mask[y, x]:
        return False, None
    S = scene.symmetries
    true = np.asarray(cam.gt_coords[y, x], dtype=np.float64)
    moved = S[:, :3, :3] @ true + S[:, :3, 3]  # (S, 3)
    return True, float(np.linalg.norm(moved - np.asarray(point, np.float64), axis=1).min())


def draw_view(scene: SceneView, d: Draw) -> DrawView:
    """The view model of one trace :class:`Draw`."""
    C, K = d.u2_view.shape
    valid = np.asarray(d.valid, dtype=bool).reshape(C, K)
    diam = scene.diameter
    # p(u2 | u1, c): one softmax over all lines per c
    if d.lines:
        logp = np.concatenate([ln.log_p_u2 for ln in d.lines], axis=1)
        p = normalised_u2(logp)
    else:
        p = np.zeros((C, 0))
    mix = p.mean(axis=0) if p.shape[0] else np.zeros(p.shape[1])
    lines, start = [], 0
    for ln in d.lines:
        n = ln.log_p_u2.shape[1]
        seg = ln.segment if np.all(np.isfinite(ln.segment)) else None
        lines.append(
            LineView(
                view=int(ln.view),
                segment=seg,
                pix=np.asarray(ln.pix, dtype=np.float32),
                p_u2=p[:, start : start + n],
                p_u2_mix=mix[start : start + n],
            )
        )
        start += n
    # rays
    x = np.nan_to_num(np.asarray(d.x, dtype=np.float64))
    o1, d1 = np.asarray(d.ray1_origin, dtype=np.float64), _unit(d.ray1_dir)
    margin = RAY_MARGIN * diam
    if valid.any():
        t1 = float(((x[valid] - o1) @ d1).max()) + margin
    else:
        t1 = float(np.linalg.norm(scene.centre - o1)) + 0.6 * diam
    o2, d2 = np.asarray(d.ray2_origin, dtype=np.float64), _unit(d.ray2_dir)
    t2 = np.einsum("ckj,ckj->ck", x - o2, d2) + margin
    rays2 = np.stack([o2, o2 + d2 * t2[..., None]], axis=2)
    p_c = np.asarray(d.p_c, dtype=np.float64)
    level = style.heat_levels(p_c)
    peak = int(np.argmax(p_c))
    on_object, peak_err = surface_point_error(scene, int(d.view), d.pix, scene.surface[peak])
    return DrawView(
        draw=d,
        index=int(d.index),
        view=int(d.view),
        pix=np.asarray(d.pix, dtype=np.float64),
        label="probe" if d.index < 0 else f"draw {d.index}",
        p_c=p_c,
        p_c_level=level,
        p_c_colors=style.heat_colors(level),
        c=np.asarray(d.c, dtype=np.float64),
        c_err=d.c_err,
        c_colors=style.palette(C),
        lines=lines,
        valid=valid,
        u2_view=np.asarray(d.u2_view),
        u2_pix=np.asarray(d.u2_pix, dtype=np.float64),
        x=x,
        x_err=d.x_err,
        x_colors=style.err_colors(d.x_err, diam, C * K).reshape(C, K, 3),
        ray1=np.stack([o1, o1 + t1 * d1]),
        rays2=rays2,
        peak=peak,
        on_object=on_object,
        peak_err=peak_err,
    )
