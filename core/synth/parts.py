"""Procedural T-LESS-like industrial parts (grey plastic electrical parts).

Every part is a watertight triangle mesh in millimetres, in its object frame
(``obj``): the origin is the centre of the axis-aligned bounding box and every
symmetry axis passes through it. The parts are fixed: :func:`make_parts` takes no
seed and always returns the same meshes, so every generated dataset shares them.

Symmetry classes (BOP semantics: each listed transform ``obj_T_obj`` maps the
model onto itself; the identity is never listed):

====  ================  ===============================================
 id    name              symmetry
====  ================  ===============================================
 1     socket_box        none (asymmetric)
 2     plug_block        discrete 2-fold about z
 3     square_socket     discrete 4-fold about z
 4     round_cap         continuous about z
 5     ribbed_knob       discrete 12-fold about z ("nearly continuous":
                         listed as 11 discrete rotations, as BOP does
                         for high-order discrete symmetries)
 6     spacer            continuous about z plus a discrete 180 degree
                         flip about x (both ends alike)
 7     keyed_bushing     none: a revolved body whose small key slot and
                         tab break the rotational symmetry (listed
                         without symmetry, as T-LESS lists parts whose
                         small features break an otherwise round shape)
====  ================  ===============================================

Meshes are built with manifold3d (2-D profiles, extrusion, revolution and
booleans); all circle discretisations use segment counts that are multiples of
the discrete symmetry orders so that the listed symmetries are exact for the
triangle meshes too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from importlib import metadata

import manifold3d as mf
import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from core.errors import SetupError

# Segments for full circles: a multiple of 24, so 2-, 4-, 8- and 12-fold
# rotations of every circle map its vertices onto vertices.
_SEG = 96
_SEG_SMALL = 48


@dataclass
class Part:
    """One object model.

    Attributes:
        obj_id: BOP object id (1-based).
        name: short descriptive name.
        mesh: watertight triangle mesh, vertices ``(V, 3)`` in mm, object frame.
        symmetries_discrete: ``obj_T_obj`` ``(4, 4)`` transforms (mm) mapping the
            model onto itself, identity excluded (BOP ``symmetries_discrete``).
        symmetries_continuous: BOP ``symmetries_continuous`` entries, dicts with
            ``axis`` (3 floats, unit) and ``offset`` (3 floats, mm), object frame.
        symmetry_class: one of ``none``, ``discrete-2``, ``discrete-4``,
            ``continuous``, ``discrete-12``, ``continuous+flip``.
    """

    obj_id: int
    name: str
    mesh: trimesh.Trimesh
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[dict] = field(default_factory=list)
    symmetry_class: str = "none"


# --------------------------------------------------------------------------- helpers


def rot_z(deg: float) -> np.ndarray:
    """``(4, 4)`` rotation by ``deg`` degrees about the z axis."""
    return _rot(np.array([0.0, 0.0, 1.0]), deg)


def rot_x(deg: float) -> np.ndarray:
    """``(4, 4)`` rotation by ``deg`` degrees about the x axis."""
    return _rot(np.array([1.0, 0.0, 0.0]), deg)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """``(4, 4)`` rotation about a unit axis; exact zeros/ones at multiples of 90 degrees."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    # Snap the tiny residues of cos/sin at multiples of 90 degrees to exact values.
    c = float(np.round(c)) if abs(c - np.round(c)) < 1e-12 else float(c)
    s = float(np.round(s)) if abs(s - np.round(s)) < 1e-12 else float(s)
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    R = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _rounded_rect(w: float, h: float, r: float) -> mf.CrossSection:
    """Rectangle ``w x h`` mm centred at the origin with corner radius ``r``."""
    return mf.CrossSection.square((w - 2 * r, h - 2 * r), center=True).offset(
        r, mf.JoinType.Round, circular_segments=_SEG_SMALL
    )


def _box(sx: float, sy: float, sz: float, at=(0.0, 0.0, 0.0)) -> mf.Manifold:
    """Axis-aligned box of size ``(sx, sy, sz)`` mm centred at ``at``."""
    return mf.Manifold.cube((sx, sy, sz), center=True).translate(tuple(float(v) for v in at))


def _cyl(r: float, h: float, at=(0.0, 0.0, 0.0), seg: int = _SEG_SMALL) -> mf.Manifold:
    """Cylinder along z, radius ``r``, height ``h``, centred at ``at`` (mm)."""
    return mf.Manifold.cylinder(h, r, r, seg, center=True).translate(tuple(float(v) for v in at))


def _slab(cs: mf.CrossSection, z0: float, z1: float) -> mf.Manifold:
    """Extrude a cross-section between heights ``z0 < z1`` (mm)."""
    return mf.Manifold.extrude(cs, z1 - z0).translate((0.0, 0.0, z0))


def _revolve(profile: list[tuple[float, float]], seg: int = _SEG) -> mf.Manifold:
    """Revolve a closed (r, z) profile (r >= 0, counter-clockwise) about the z axis."""
    return mf.Manifold.revolve(mf.CrossSection([np.asarray(profile, dtype=float)]), seg)


def _to_trimesh(m: mf.Manifold) -> trimesh.Trimesh:
    """Manifold -> trimesh, centred on its bounding-box centre."""
    mesh = m.to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    tm = trimesh.Trimesh(verts, faces, process=True)
    centre = 0.5 * (tm.bounds[0] + tm.bounds[1])
    # Round to 1e-9 mm so symmetric parts stay exactly centred despite float noise.
    tm.apply_translation(-np.round(centre, 9))
    tm.fix_normals()
    return tm


# --------------------------------------------------------------------------- parts


def _socket_box() -> mf.Manifold:
    """Asymmetric box: socket recess and slot on top, one side tab, a corner notch."""
    body = _slab(_rounded_rect(82.0, 56.0, 6.0), -18.0, 18.0)
    # Round socket recess on top, off-centre towards +x, with two pin holes.
    body -= _cyl(15.0, 12.0, at=(16.0, 0.0, 14.0), seg=_SEG)
    body -= _cyl(2.6, 20.0, at=(10.0, 0.0, 8.0))
    body -= _cyl(2.6, 20.0, at=(22.0, 0.0, 8.0))
    # Rectangular switch slot towards -x.
    body -= _box(14.0, 26.0, 10.0, at=(-22.0, 6.0, 16.0))
    # Mounting tab on the +y side near the -x end, at the bottom, with a hole.
    tab = _slab(_rounded_rect(20.0, 26.0, 5.0), -18.0, -12.0).translate((-26.0, 32.0, 0.0))
    tab -= _cyl(3.2, 20.0, at=(-26.0, 38.0, -15.0))
    body += tab
    # Notch cut into one bottom edge (-y, +x) and a small ridge on the -x face.
    body -= _box(18.0, 10.0, 10.0, at=(30.0, -28.0, -16.0))
    body += _box(4.0, 30.0, 6.0, at=(-42.0, -6.0, 4.0))
    return body


def _plug_block() -> mf.Manifold:
    """2-fold (about z) block: two pin holes, a central boss, tabs at both ends."""
    body = _slab(_rounded_rect(90.0, 44.0, 5.0), -15.0, 15.0)
    for sx in (-1.0, 1.0):
        body -= _cyl(4.0, 24.0, at=(18.0 * sx, 0.0, 12.0))
        # End tabs at the bottom, each with a screw hole; offset in y oppositely so
        # that the only symmetry is the 180 degree rotation about z (no mirror).
        tab = _slab(_rounded_rect(22.0, 30.0, 6.0), -15.0, -9.0).translate((50.0 * sx, 0.0, 0.0))
        tab -= _cyl(3.0, 20.0, at=(54.0 * sx, 0.0, -12.0))
        body += tab
        # Ribs on the long sides, staggered (+x on +y, -x on -y).
        body += _box(20.0, 4.0, 18.0, at=(22.0 * sx, 23.0 * sx, -2.0))
    body += _cyl(9.0, 12.0, at=(0.0, 0.0, 19.0))
    body -= _cyl(3.0, 20.0, at=(0.0, 0.0, 22.0))
    return body


def _square_socket() -> mf.Manifold:
    """4-fold (about z) socket: square body on a wider flange, round recess, 4 holes."""
    flange = _slab(_rounded_rect(78.0, 78.0, 10.0), -22.0, -16.0)
    body = _slab(_rounded_rect(62.0, 62.0, 8.0), -16.0, 20.0)
    body += flange
    body -= _cyl(20.0, 20.0, at=(0.0, 0.0, 18.0), seg=_SEG)
    body += _cyl(6.0, 14.0, at=(0.0, 0.0, 10.0))
    for k in range(4):
        a = np.deg2rad(45.0 + 90.0 * k)
        body -= _cyl(3.5, 30.0, at=(33.0 * np.cos(a), 33.0 * np.sin(a), 10.0))
        b = np.deg2rad(90.0 * k)
        # Small clip on each side of the flange.
        clip = _box(10.0, 4.0, 10.0).rotate((0.0, 0.0, 90.0 * k + 90.0))
        body += clip.translate((41.0 * np.cos(b), 41.0 * np.sin(b), -14.0))
    return body


def _round_cap() -> mf.Manifold:
    """Continuous (about z) stepped cap with a groove and a blind bore."""
    profile = [
        (0.0, 0.0),
        (40.0, 0.0),
        (40.0, 8.0),
        (36.0, 12.0),
        (31.0, 12.0),
        (31.0, 18.0),
        (28.0, 20.0),
        (31.0, 22.0),
        (31.0, 32.0),
        (24.0, 38.0),
        (22.0, 46.0),
        (9.0, 46.0),
        (9.0, 32.0),
        (0.0, 32.0),
    ]
    return _revolve(profile)


def _ribbed_knob() -> mf.Manifold:
    """12-fold knob: a revolved body with 12 radial ribs and a flat top."""
    profile = [
        (0.0, 0.0),
        (34.0, 0.0),
        (34.0, 5.0),
        (27.0, 7.0),
        (27.0, 30.0),
        (20.0, 34.0),
        (0.0, 34.0),
    ]
    body = _revolve(profile)
    for k in range(12):
        rib = _box(10.0, 5.0, 22.0, at=(30.0, 0.0, 17.0)).rotate((0.0, 0.0, 30.0 * k))
        body += rib
    body -= _cyl(5.0, 30.0, at=(0.0, 0.0, 0.0))
    return body


def _spacer() -> mf.Manifold:
    """Continuous (about z) tube with flanges at both ends: also a 2-fold flip about x."""
    h = 30.0
    profile = [
        (12.0, -h),
        (36.0, -h),
        (36.0, -h + 6.0),
        (27.0, -h + 8.0),
        (27.0, -4.0),
        (24.0, -2.0),
        (24.0, 2.0),
        (27.0, 4.0),
        (27.0, h - 8.0),
        (36.0, h - 6.0),
        (36.0, h),
        (12.0, h),
    ]
    return _revolve(profile)


def _keyed_bushing() -> mf.Manifold:
    """Nearly round bushing: revolved, but a key slot and a small tab break the symmetry."""
    profile = [
        (10.0, 0.0),
        (30.0, 0.0),
        (30.0, 10.0),
        (22.0, 12.0),
        (22.0, 40.0),
        (10.0, 40.0),
    ]
    body = _revolve(profile)
    body -= _box(8.0, 6.0, 34.0, at=(0.0, 10.0, 25.0))  # key slot in the bore
    body += _box(6.0, 6.0, 8.0, at=(0.0, -32.0, 5.0))  # small tab on the flange
    return body


_BUILDERS = [
    (1, "socket_box", _socket_box, "none"),
    (2, "plug_block", _plug_block, "discrete-2"),
    (3, "square_socket", _square_socket, "discrete-4"),
    (4, "round_cap", _round_cap, "continuous"),
    (5, "ribbed_knob", _ribbed_knob, "discrete-12"),
    (6, "spacer", _spacer, "continuous+flip"),
    (7, "keyed_bushing", _keyed_bushing, "none"),
]

_Z_AXIS = {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}


def _symmetries(cls: str) -> tuple[list[np.ndarray], list[dict]]:
    """BOP symmetry lists for a symmetry class (all axes through the origin)."""
    if cls == "none":
        return [], []
    if cls == "discrete-2":
        return [rot_z(180.0)], []
    if cls == "discrete-4":
        return [rot_z(90.0 * k) for k in (1, 2, 3)], []
    if cls == "discrete-12":
        return [rot_z(30.0 * k) for k in range(1, 12)], []
    if cls == "continuous":
        return [], [dict(_Z_AXIS)]
    if cls == "continuous+flip":
        return [rot_x(180.0)], [dict(_Z_AXIS)]
    raise ValueError(f"unknown symmetry class {cls!r}")


_CACHE: list[Part] | None = None

#: manifold3d releases that tessellate the parts exactly as ``sample_scenes/models/`` holds
#: them (checked: 3.4.1, 3.5.0, 3.5.4, 3.5.5; 3.0.1, 3.3.2 and 4.0.0 give other meshes).
MANIFOLD_RANGE = ((3, 4, 1), (3, 6, 0))


def check_manifold_version(version: str | None = None) -> None:
    """Raise :class:`SetupError` unless manifold3d is in :data:`MANIFOLD_RANGE`.

    Another release would build other triangle meshes (or fail: 4.0 changed its API), so a
    generated dataset would silently hold other objects than the shipped model expects.
    """
    version = version if version is not None else metadata.version("manifold3d")
    nums = tuple(int(n) for n in re.findall(r"\d+", version)[:3])
    lo, hi = MANIFOLD_RANGE
    if not lo <= nums < hi:
        want = f">={'.'.join(map(str, lo))},<{hi[0]}.{hi[1]}"
        raise SetupError(
            f"manifold3d {version} is installed; the procedural parts need manifold3d{want} "
            f"(other releases tessellate them differently from sample_scenes/models): "
            f"pip install 'manifold3d{want}'"
        )


def make_parts() -> list[Part]:
    """The fixed set of object models (ids 1..7), independent of any seed.

    Returns:
        A new list of :class:`Part` (meshes are copies; callers may modify them).
    """
    global _CACHE
    if _CACHE is None:
        check_manifold_version()
        parts = []
        for obj_id, name, build, cls in _BUILDERS:
            mesh = _to_trimesh(build())
            disc, cont = _symmetries(cls)
            parts.append(Part(obj_id, name, mesh, disc, cont, cls))
        _CACHE = parts
    return [
        Part(
            p.obj_id,
            p.name,
            p.mesh.copy(),
            [S.copy() for S in p.symmetries_discrete],
            [{k: list(v) for k, v in s.items()} for s in p.symmetries_continuous],
            p.symmetry_class,
        )
        for p in _CACHE
    ]


# --------------------------------------------------------------------------- models_info


def mesh_diameter(vertices: np.ndarray) -> float:
    """Exact diameter (max pairwise distance, mm) of a point set ``(N, 3)`` via its hull."""
    pts = np.asarray(vertices, dtype=np.float64)
    try:
        pts = pts[ConvexHull(pts).vertices]
    except Exception:  # degenerate (flat) point sets: use all points
        pass
    if len(pts) < 2:
        return 0.0
    return float(pdist(pts).max())


def models_info_entry(
    mesh: trimesh.Trimesh,
    symmetries_discrete: list[np.ndarray] | None = None,
    symmetries_continuous: list[dict] | None = None,
) -> dict:
    """The BOP ``models_info.json`` entry of one model.

    Args:
        mesh: the model, vertices ``(V, 3)`` mm in the object frame.
        symmetries_discrete: ``(4, 4)`` ``obj_T_obj`` transforms (identity excluded).
        symmetries_continuous: dicts with ``axis`` (3,) and ``offset`` (3,) mm.

    Returns:
        ``{"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}``
        plus ``symmetries_discrete`` (each 16 floats, row-major) and
        ``symmetries_continuous`` when non-empty (BOP omits empty lists).
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    info: dict = {"diameter": mesh_diameter(v)}
    for i, ax in enumerate("xyz"):
        info[f"min_{ax}"] = float(lo[i])
    for i, ax in enumerate("xyz"):
        info[f"size_{ax}"] = float(hi[i] - lo[i])
    if symmetries_discrete:
        info["symmetries_discrete"] = [
            [float(x) for x in np.asarray(S, dtype=np.float64).reshape(16)]
            for S in symmetries_discrete
        ]
    if symmetries_continuous:
        info["symmetries_continuous"] = [
            {
                "axis": [float(x) for x in s["axis"]],
                "offset": [float(x) for x in s["offset"]],
            }
            for s in symmetries_continuous
        ]
    return info
