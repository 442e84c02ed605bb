"""Every colour, heat map and error scale the two viewers use (one source; numpy only).

- Poses: GT green, the estimate blue, a triplet's or hypothesis's pose an orange ghost, a
  refinement iterate purple.
- Probabilities (p(c|u1), p(u2|u1,c), mask probabilities): one heat map, dark blue (cold)
  -> teal -> green -> yellow (hot), on a log scale over :data:`HEAT_DECADES` decades below
  the maximum (:func:`heat_levels`); values under that floor are not drawn.
- Errors (mm): green at 0, yellow at :data:`ERR_YELLOW` (5 %) of the object's diameter,
  red at :data:`ERR_RED` (10 %) and beyond; grey where no GT is known (:func:`err_colors`).
- Drawn object points c: one :data:`PALETTE` colour each; their u2 rays share it.
"""

from __future__ import annotations

import numpy as np

Color = tuple[int, int, int]

GT_COLOR: Color = (60, 200, 110)
EST_COLOR: Color = (70, 130, 255)
GHOST_COLOR: Color = (255, 150, 30)
REFINE_COLOR: Color = (200, 120, 255)
U1_COLOR: Color = (230, 30, 30)  # u1, its ray, the active camera
U1_SAMPLES_COLOR: Color = (255, 40, 200)  # every drawn u1 (masks stage)
LINE_COLOR: Color = (0, 230, 255)  # epipolar lines, crop boxes
TRIANGLE_X_COLOR: Color = (0, 200, 255)  # a triplet's world triangle (x)
TRIANGLE_C_COLOR: Color = (255, 60, 160)  # its object triangle at the triplet's pose
UNKNOWN_COLOR: Color = (170, 170, 170)  # an error where no GT is known
FRUSTUM_COLOR: Color = (40, 40, 40)
SNR_COLOR: Color = (255, 200, 60)
SCORE_COLORS: dict[str, Color] = {
    "total": (255, 255, 255),
    "mask": (90, 200, 255),
    "corr": (255, 150, 40),
}
ERROR_SERIES_COLOR: Color = U1_COLOR

#: one colour per drawn object point c (its rays share it).
PALETTE = np.array(
    [
        (230, 25, 75),
        (60, 180, 75),
        (0, 130, 200),
        (245, 130, 48),
        (145, 30, 180),
        (70, 240, 240),
        (240, 50, 230),
        (210, 245, 60),
        (128, 128, 0),
        (0, 128, 128),
    ],
    dtype=np.uint8,
)

#: error colour scale, as fractions of the object's diameter.
ERR_YELLOW = 0.05
ERR_RED = 0.10
#: heat-map floor: decades below the maximum.
HEAT_DECADES = 3.0

_HEAT_ANCHORS = np.array(
    [(30, 20, 70), (50, 80, 150), (30, 150, 140), (110, 200, 80), (255, 230, 40)], np.float64
)
_ERR_ANCHORS = np.array([(0, 200, 60), (255, 220, 0), (230, 20, 20)], np.float64)


def _ramp(t: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(N,) t in [0, 1] -> (N, 3) uint8, piecewise linear between equally spaced anchors."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64).reshape(-1)), 0.0, 1.0)
    pos = np.linspace(0.0, 1.0, len(anchors))
    rgb = np.stack([np.interp(t, pos, anchors[:, k]) for k in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8)


#: (256, 3) uint8 heat-map table (index = round(255 t)).
HEAT_LUT = _ramp(np.linspace(0.0, 1.0, 256), _HEAT_ANCHORS)


def heat_colors(t: np.ndarray) -> np.ndarray:
    """(N,) levels in [0, 1] (:func:`heat_levels`) -> (N, 3) uint8 heat-map colours."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64).reshape(-1)), 0.0, 1.0)
    return HEAT_LUT[np.round(t * 255).astype(np.int64)]


def heat_levels(values: np.ndarray, decades: float = HEAT_DECADES) -> np.ndarray:
    """(N,) non-negative values -> (N,) levels in [0, 1] on a log scale: 1 at the maximum,
    0 at ``decades`` orders of magnitude below it and under (or where the value is 0)."""
    v = np.clip(np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0, posinf=0.0), 0, None)
    top = float(v.max()) if v.size else 0.0
    if top <= 0.0:
        return np.zeros(v.shape)
    with np.errstate(divide="ignore"):
        t = 1.0 + np.log10(v / top) / decades
    return np.clip(np.nan_to_num(t, neginf=0.0), 0.0, 1.0)


def err_colors(err: np.ndarray | None, diameter: float, n: int = 0) -> np.ndarray:
    """(N,) errors in mm -> (N, 3) uint8 on the one error scale: green 0, yellow at
    ``ERR_YELLOW * diameter``, red from ``ERR_RED * diameter``; ``err`` None: ``n`` greys.
    A NaN error (unknown) is grey too."""
    if err is None:
        return np.tile(np.array(UNKNOWN_COLOR, dtype=np.uint8), (int(n), 1))
    e = np.asarray(err, dtype=np.float64).reshape(-1)
    out = _ramp(e / (ERR_RED * float(diameter)), _ERR_ANCHORS)
    out[~np.isfinite(e)] = UNKNOWN_COLOR
    return out


def palette(n: int) -> np.ndarray:
    """(n, 3) uint8: the colours of drawn object points c0 .. c{n-1}."""
    return PALETTE[np.arange(int(n)) % len(PALETTE)]


def mask_overlay(rgb: np.ndarray, prob: np.ndarray, alpha: float = 0.65) -> np.ndarray:
    """(r, r, 3) uint8: the crop blended with the heat map of mask probabilities (r, r)
    in [0, 1] (linear in the probability, not logarithmic)."""
    p = np.clip(np.asarray(prob, dtype=np.float64), 0.0, 1.0)
    heat = heat_colors(p.reshape(-1)).reshape(*p.shape, 3).astype(np.float32)
    a = ((alpha * p) * 0.5 + alpha * 0.5)[..., None]
    out = rgb.astype(np.float32) * (1 - a) + heat * a
    return out.clip(0, 255).astype(np.uint8)


def mask_rgba(prob: np.ndarray) -> np.ndarray:
    """(r, r, 4) uint8: mask probabilities (r, r) as heat colours with alpha 80 p (an
    overlay drawn over the crop by a viewer that blends, e.g. rerun)."""
    p = np.clip(np.asarray(prob, dtype=np.float64), 0.0, 1.0)
    rgb = heat_colors(p.reshape(-1)).reshape(*p.shape, 3)
    return np.concatenate([rgb, (p * 80).astype(np.uint8)[..., None]], axis=-1)


def err_legend() -> str:
    """One line that says what the error colours mean."""
    return (
        f"error colours: green 0 -> yellow at {100 * ERR_YELLOW:.0f} % of the diameter -> "
        f"red from {100 * ERR_RED:.0f} %; grey: no GT"
    )


#: detection boxes (the Detections stage): in a set of two or more, alone, matching no GT
#: instance, of another object (not linked), and a set's projected box.
DET_LINKED_COLOR: Color = (60, 200, 110)
DET_UNLINKED_COLOR: Color = (255, 200, 40)
DET_FALSE_POSITIVE_COLOR: Color = (230, 30, 30)
DET_OTHER_COLOR: Color = (150, 150, 150)
DET_PROJECTED_COLOR: Color = LINE_COLOR
#: the chosen set's links across views, and its members' single-view estimates (ghosts).
DET_LINK_COLOR: Color = (255, 255, 255)
DET_GHOST_COLOR: Color = GHOST_COLOR
