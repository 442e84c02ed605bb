"""Square image crops of one object instance in several linked views, with GT in crop coordinates.

A crop is a square region of the full image around the projected object, resampled to
``res x res``. Pixel centres are at integer coordinates in both images, so a full-image pixel
``u`` maps to ``u_crop = s * (u + 0.5 - x0) - 0.5`` with ``s = res / side`` and the crop's
top-left edge at ``x0``; ``K_crop = A @ K`` with that affine map ``A``. Two rules place the
square (``geometry``):

- ``reference`` (the default; EpiSurfEmb's ``MultiViewCropper``, ``RandomRotatedMaskCrop``
  without rotation or offset, box from the hull): with ``lo, hi`` the extremes of the
  projected convex hull's vertices (pixel-centre coordinates), ``side = pad * max(hi - lo)``
  and ``u_crop = s * (u - (lo + hi) / 2) + res / 2`` (:func:`reference_crop_box`);
- ``edges`` (what training's renders use): the extent of the
  projected pixels' edges, ``side = pad * max(hi - lo + 1)``, centred on the crop centre
  (:func:`crop_box`): 1 px more extent (~0.7 % in scale at 224 px) and a shift of
  ``s/2 - 1/2`` crop px (< 0.5 px).

The RGB image is resampled with ``interpolation``: ``nearest`` (the default, the reference's:
it passes ``rgb_interpolation=cv2.INTER_LINEAR``, the integer 1, and its apply step draws
``np.random.choice(1)``, always 0 = ``cv2.INTER_NEAREST``) or ``bilinear``.

The GT object-coordinate image and the full (amodal) mask come from exact ray
casting of the mesh through every crop pixel centre (no 8-bit colour coding);
the visible mask is the dataset's ``mask_visib`` resampled (nearest) and
limited to the full mask.

A detection's crop (:func:`detection_crop_view`) is the reference's ``DetectorCropDataset``
crop at inference: the detector's box rounded to whole pixels, the same square rule as
``reference`` on its corners (:func:`detection_crop_affine`), the RGB image bilinear (the
inference auxs pass the tuple ``(cv2.INTER_LINEAR,)``), no GT fields.

Typical use::

    from core.data.bop import BopDataset
    from core.data.crops import gt_crop_set
    ds = BopDataset("sample_scenes")
    crops = gt_crop_set(ds, scene_id=1)          # first 4-view group, first instance
    crops.views[0].K_crop, crops.world_T_obj      # (3, 3), (4, 4) mm
    det = gt_detections(ds, 1)[0]                  # core.data.detections
    view = detection_crop_view(ds.scene(1), det)   # view.K_crop, view.rgb, view.mask_input
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from core.data.bop import BopDataset, GtInstance, Scene
from core.data.detections import Detection
from core.data.groups import LinkedInstance, ViewGroup, linked_instances, scene_groups
from core.data.projection import outline_points, project_points
from core.errors import DataError


@dataclass
class CropView:
    """One view of a linked instance, cropped to ``res x res``.

    Attributes:
        scene_id, im_id, gt_id, obj_id: where it comes from.
        rgb: (r, r, 3) uint8 crop.
        K_crop: (3, 3) intrinsics of the crop.
        cam_T_world: (4, 4) camera extrinsics (``world_T_cam`` is its inverse).
        box: (x0, y0, side) crop square in full-image edge coordinates, pixels.
        image_size: (width, height) of the full image.
        K: (3, 3) intrinsics of the full image.
        cam_T_obj: (4, 4) GT pose of the object in this camera, mm (None without GT).
        mask_full: (r, r) bool GT amodal mask (None without GT).
        mask_visib: (r, r) bool GT visible mask (None without GT).
        obj_coords: (r, r, 3) float32 GT object coordinates of the first surface hit, mm;
            0 outside ``mask_full`` (None without GT).
        depth: (r, r) float32 dataset depth in mm, nearest-resampled (None if absent).
        detection: the detection a detection crop was made from (None for GT crops).
        mask_input: (r, r) float32 in [0, 1], the detection's mask in the crop (a model's
            mask channel; None without one).
    """

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    rgb: np.ndarray
    K_crop: np.ndarray
    cam_T_world: np.ndarray
    box: tuple[float, float, float]
    image_size: tuple[int, int]
    K: np.ndarray
    cam_T_obj: np.ndarray | None = None
    mask_full: np.ndarray | None = None
    mask_visib: np.ndarray | None = None
    obj_coords: np.ndarray | None = None
    depth: np.ndarray | None = None
    detection: Detection | None = None
    mask_input: np.ndarray | None = None

    @property
    def res(self) -> int:
        return self.rgb.shape[0]

    @property
    def world_T_cam(self) -> np.ndarray:
        return np.linalg.inv(self.cam_T_world)


@dataclass
class CropSet:
    """Linked crops of one object instance in 1 to V views.

    Attributes:
        obj_id: object id; ``gt_id``: GT index linking the views.
        views: the crops, in the group's view order.
        world_T_obj: (4, 4) GT pose in the world frame, mm (None without GT).
    """

    scene_id: int
    group_id: int
    gt_id: int
    obj_id: int
    views: list[CropView]
    world_T_obj: np.ndarray | None = None

    @property
    def res(self) -> int:
        return self.views[0].res

    def __len__(self) -> int:
        return len(self.views)


def crop_box(points_2d: np.ndarray, pad: float = 1.2) -> tuple[float, float, float]:
    """Square crop ``(x0, y0, side)`` in edge coordinates around 2D points (N, 2), pixels, by
    the ``edges`` rule (the pixels' edges' extent x ``pad``, centred; training's renders)."""
    lo, hi = points_2d.min(axis=0) - 0.5, points_2d.max(axis=0) + 0.5
    centre = (lo + hi) / 2
    side = float(max(hi - lo) * pad)
    return float(centre[0] - side / 2), float(centre[1] - side / 2), side


def reference_crop_box(
    points_2d: np.ndarray, pad: float = 1.2, res: int = 224
) -> tuple[float, float, float]:
    """The reference's crop square ``(x0, y0, side)`` (edge coordinates, pixels) around 2D
    points (N, 2): ``side = pad * max(hi - lo)`` of the points' extremes ``lo, hi``, their
    midpoint mapped to ``res / 2`` (``surfemb/data/std_auxs.py``,
    ``RandomRotatedMaskCropDefinition``); with :func:`crop_affine` at the same ``res``."""
    lo, hi = points_2d.min(axis=0), points_2d.max(axis=0)
    centre = (lo + hi) / 2
    side = float(max(hi - lo) * pad)
    # u_crop = s (u + 0.5 - x0) - 0.5 = s (u - centre) + res / 2 with s = res / side
    x0, y0 = centre + 0.5 - (res / 2 + 0.5) * side / res
    return float(x0), float(y0), side


CROP_GEOMETRIES = ("reference", "edges")
CROP_INTERPOLATIONS = ("nearest", "bilinear")


def square_around(
    points_2d: np.ndarray, pad: float, res: int, geometry: str = "reference"
) -> tuple[float, float, float]:
    """The crop square around 2D points (N, 2) by ``geometry`` (see the module doc)."""
    if geometry == "reference":
        return reference_crop_box(points_2d, pad, res)
    if geometry == "edges":
        return crop_box(points_2d, pad)
    raise ValueError(f"crop geometry must be one of {', '.join(CROP_GEOMETRIES)}, got {geometry!r}")


def crop_affine(box: tuple[float, float, float], res: int) -> np.ndarray:
    """(3, 3) map from full-image pixel coordinates to crop pixel coordinates."""
    x0, y0, side = box
    s = res / side
    return np.array([[s, 0, s * (0.5 - x0) - 0.5], [0, s, s * (0.5 - y0) - 0.5], [0, 0, 1.0]])


def _warp(img: np.ndarray, A: np.ndarray, res: int, nearest: bool) -> np.ndarray:
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(
        img, A[:2], (res, res), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def ray_cast_coords(
    mesh: trimesh.Trimesh, cam_T_obj: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Exact object coordinates of the first surface hit through every pixel centre.

    Args:
        mesh: object mesh, mm.
        cam_T_obj: (4, 4) pose.
        K: (3, 3) intrinsics of the image.
        width, height: image size.

    Returns:
        mask (H, W) bool and coords (H, W, 3) float32 object-frame mm (0 where no hit).

    With the whole object in front of the camera, only the pixels within the bounding box of
    its convex hull's projection are cast (a hit projects inside it: the same hits, ~2x fewer
    rays in a crop around the object).
    """
    obj_T_cam = np.linalg.inv(cam_T_obj)
    x0, y0, x1, y1 = _hull_box(mesh, cam_T_obj, K, width, height)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1).astype(np.float64)
    dirs_cam = pix @ np.linalg.inv(K).T
    dirs = dirs_cam @ obj_T_cam[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(obj_T_cam[:3, 3], dirs.shape)
    locs, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    flat = ys.ravel()[ray_idx] * width + xs.ravel()[ray_idx]
    mask = np.zeros(width * height, dtype=bool)
    coords = np.zeros((width * height, 3), dtype=np.float32)
    mask[flat] = True
    coords[flat] = locs
    return mask.reshape(height, width), coords.reshape(height, width, 3)


def _hull_box(
    mesh: trimesh.Trimesh, cam_T_obj: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[int, int, int, int]:
    """Pixel range ``x0 <= x < x1``, ``y0 <= y < y1`` whose centres can see the mesh: the
    bounding box of the projected :func:`outline_points`, a pixel of margin for rounding,
    clipped to the image; the whole image when one of them is not in front of the camera."""
    uv, depth = project_points(outline_points(mesh), cam_T_obj, K)
    if len(depth) == 0 or not np.all(depth > 1e-6):
        return 0, 0, width, height
    lo = np.floor(uv.min(0)).astype(np.int64) - 1
    hi = np.ceil(uv.max(0)).astype(np.int64) + 2
    x0, y0 = (int(v) for v in np.clip(lo, 0, [width, height]))
    x1, y1 = (int(v) for v in np.clip(hi, 0, [width, height]))
    return x0, y0, max(x0, x1), max(y0, y1)


def _check_crop_options(res: int, interpolation: str, pad: float) -> None:
    """ValueError / DataError for an unknown resampling or a bad crop size or pad (the crop
    side / the box's longer side)."""
    if interpolation not in CROP_INTERPOLATIONS:
        raise ValueError(
            f"crop interpolation must be one of {', '.join(CROP_INTERPOLATIONS)}, "
            f"got {interpolation!r}"
        )
    if not (isinstance(res, int) and res >= 8):
        raise DataError(f"crop resolution must be a whole number of at least 8 pixels, got {res}")
    if not (np.isfinite(pad) and pad > 0):
        raise DataError(f"crop pad must be a number above 0, got {pad}")


def _gt_instance(scene: Scene, im_id: int, gt_id: int) -> GtInstance:
    """GT instance ``gt_id`` of image ``im_id``, with a clear error for a missing one."""
    gts = scene.gt(im_id)
    if not 0 <= gt_id < len(gts):
        raise DataError(
            f"{scene.path / 'scene_gt.json'}: image {im_id} has {len(gts)} instances, "
            f"no GT index {gt_id}"
        )
    return gts[gt_id]


def _warped_view(
    scene: Scene,
    im_id: int,
    gt_id: int,
    obj_id: int,
    A: np.ndarray,
    box: tuple[float, float, float],
    res: int,
    interpolation: str,
    cam_T_world: np.ndarray,
) -> CropView:
    """The crop of image ``im_id`` by the full-image-to-crop map ``A`` (3, 3): RGB resampled
    by ``interpolation``, the dataset's depth (if any) nearest, ``K_crop = A @ K``."""
    cam = scene.camera(im_id)
    rgb_full = scene.rgb(im_id)
    view = CropView(
        scene_id=scene.scene_id,
        im_id=im_id,
        gt_id=gt_id,
        obj_id=obj_id,
        rgb=_warp(rgb_full, A, res, nearest=interpolation == "nearest"),
        K_crop=A @ cam.K,
        cam_T_world=cam_T_world,
        box=box,
        image_size=(rgb_full.shape[1], rgb_full.shape[0]),
        K=cam.K,
    )
    if (scene.path / "depth").is_dir():
        depth = scene.depth(im_id)
        _same_size(depth, rgb_full, scene, "depth", im_id)
        view.depth = _warp(depth, A, res, nearest=True)
    return view


def make_crop_view(
    scene: Scene,
    im_id: int,
    gt_id: int,
    res: int = 224,
    pad: float = 1.2,
    box: tuple[float, float, float] | None = None,
    with_gt: bool = True,
    interpolation: str = "nearest",
    geometry: str = "reference",
) -> CropView:
    """Crop one view around one GT instance (or around ``box`` if given).

    Args:
        scene: the scene.
        im_id, gt_id: image and GT index.
        res: crop resolution, pixels.
        pad: crop side / longer side of the projected model's bounding box.
        box: explicit crop square (x0, y0, side); default from the GT projection.
        with_gt: also compute GT masks and object coordinates in the crop.
        interpolation: the RGB resampling, ``nearest`` (the reference) or ``bilinear``.
        geometry: the crop rule, ``reference`` or ``edges`` (module doc; without ``box``).
    """
    _check_crop_options(res, interpolation, pad)
    cam = scene.camera(im_id)
    if cam.cam_T_world is None:
        raise DataError(
            f"{scene.path / 'scene_camera.json'}: image {im_id} has no cam_R_w2c/cam_t_w2c; "
            "multi-view crops need camera extrinsics"
        )
    inst = _gt_instance(scene, im_id, gt_id)
    mesh = scene.dataset.mesh(inst.obj_id)
    if box is None:
        uv, depth = project_points(outline_points(mesh), inst.cam_T_obj, cam.K)
        if np.any(depth <= 1e-6):
            raise DataError(
                f"{scene.path / 'scene_gt.json'}: image {im_id} instance {gt_id} field "
                "'cam_t_m2c' puts the object (partly) behind the camera; expected it in front"
            )
        box = square_around(uv, pad, res, geometry)
    A = crop_affine(box, res)
    view = _warped_view(
        scene, im_id, gt_id, inst.obj_id, A, box, res, interpolation, cam.cam_T_world
    )
    if with_gt:
        _add_gt(view, scene, inst, A)
    return view


def box_crop_view(
    scene: Scene,
    im_id: int,
    obj_id: int,
    box: tuple[float, float, float],
    res: int = 224,
    interpolation: str = "nearest",
) -> CropView:
    """The crop square ``box`` (x0, y0, side) of image ``im_id`` for object ``obj_id``,
    without GT (``gt_id`` -1): the crop :func:`make_crop_view` makes around a pose that is
    no GT instance's (e.g. a detection's estimate, re-cropped for its multi-view
    refinement)."""
    _check_crop_options(res, interpolation, 1.2)
    cam = scene.camera(im_id)
    if cam.cam_T_world is None:
        raise DataError(
            f"{scene.path / 'scene_camera.json'}: image {im_id} has no cam_R_w2c/cam_t_w2c; "
            "multi-view crops need camera extrinsics"
        )
    A = crop_affine(box, res)
    return _warped_view(scene, im_id, -1, obj_id, A, box, res, interpolation, cam.cam_T_world)


def _add_gt(view: CropView, scene: Scene, inst: GtInstance, A: np.ndarray) -> None:
    """Fill the GT fields of ``view`` (the crop of ``A``, (3, 3) full image to crop):
    ``cam_T_obj``, the amodal mask and object coordinates by ray casting, the visible mask
    (nearest-resampled, within the amodal one)."""
    res, im_id = view.res, view.im_id
    mesh = scene.dataset.mesh(inst.obj_id)
    view.cam_T_obj = inst.cam_T_obj
    view.mask_full, view.obj_coords = ray_cast_coords(mesh, inst.cam_T_obj, view.K_crop, res, res)
    mask = scene.mask_visib(im_id, inst.gt_id)
    _same_size(mask, scene.rgb(im_id), scene, f"mask_visib (GT {inst.gt_id})", im_id)
    visib = _warp(mask.astype(np.uint8), A, res, nearest=True) > 0
    view.mask_visib = visib & view.mask_full


def detection_crop_affine(bbox: np.ndarray, res: int = 224, crop_scale: float = 1.2) -> np.ndarray:
    """The reference's crop of a detection box (``RandomRotatedMaskCrop`` with ``use_bbox``,
    no rotation, no offset): (3, 3) map from full-image to crop pixels.

    The box (left, top, right, bottom) is rounded to whole pixels (``.round().astype(int)``),
    ``s = res / max(bottom - top, right - left) / crop_scale`` and the box's centre
    ``((left + right) / 2, (top + bottom) / 2)`` maps to ``res / 2``:
    ``u_crop = s * (u - cx) + res / 2`` (the same square as :func:`reference_crop_box` of the
    rounded corners).
    """
    left, top, right, bottom = (int(v) for v in np.round(np.asarray(bbox, dtype=np.float64)))
    extent = max(bottom - top, right - left)
    if extent <= 0:
        raise DataError(
            f"detection box {np.asarray(bbox).tolist()} rounds to an empty box; nothing to crop"
        )
    cx, cy = (left + right) / 2, (top + bottom) / 2
    s = res / extent / crop_scale
    M = np.array([[1.0, -0.0, -cx], [0.0, 1.0, -cy]]) * s
    M[:, 2] += res / 2
    return np.concatenate([M, [[0.0, 0.0, 1.0]]])


def detection_crop_view(
    scene: Scene,
    detection: Detection,
    res: int = 224,
    crop_scale: float = 1.2,
    interpolation: str = "bilinear",
    with_gt: bool = True,
) -> CropView:
    """The crop of one detection as the reference's ``DetectorCropDataset`` with the inference
    auxs of ``from_detections=True`` (``surface_embedding.py:get_infer_auxs``).

    The map is :func:`detection_crop_affine`; the RGB image is resampled bilinearly (the
    auxs' ``rgb_interpolation=(cv2.INTER_LINEAR,)``; ``interpolation`` may ask for
    ``nearest``), the depth nearest as in GT crops. A detection's mask becomes
    ``mask_input``, what a model with a mask channel reads: the folder format's crop mask as
    it is, a full-image mask (RLE) resampled as the reference's GT-detection script makes its
    crop masks (0/255, bilinear); both / 255. ``gt_id`` is the detection's (-1 for a
    detector's); where it names a GT instance (GT and simulated detections) and ``with_gt``,
    the GT fields are filled as :func:`make_crop_view` fills them (the oracle model reads
    them; the estimators never do). Camera extrinsics are the dataset's, or the identity where
    it has none (world = camera: a single-view crop needs none).
    """
    _check_crop_options(res, interpolation, crop_scale)
    if detection.scene_id != scene.scene_id:
        raise ValueError(f"detection of scene {detection.scene_id} given scene {scene.scene_id}")
    A = detection_crop_affine(detection.bbox, res, crop_scale)
    s = A[0, 0]  # crop_affine's square: A[:, 2] = s (0.5 - (x0, y0)) - 0.5
    box = (0.5 - (A[0, 2] + 0.5) / s, 0.5 - (A[1, 2] + 0.5) / s, res / s)
    cam = scene.camera(detection.im_id)
    cam_T_world = np.eye(4) if cam.cam_T_world is None else cam.cam_T_world
    view = _warped_view(
        scene,
        detection.im_id,
        detection.gt_id,
        detection.obj_id,
        A,
        box,
        res,
        interpolation,
        cam_T_world,
    )
    view.detection = detection
    if with_gt and detection.gt_id >= 0:
        _add_gt(view, scene, _gt_instance(scene, detection.im_id, detection.gt_id), A)
    mask = _detection_mask_crop(detection, A, res, view.image_size)
    if mask is not None:
        view.mask_input = (mask / 255).astype(np.float32)
    return view


def _detection_mask_crop(
    detection: Detection, A: np.ndarray, res: int, image_size: tuple[int, int]
) -> np.ndarray | None:
    """(res, res) uint8 crop mask of a detection (0-255), or None without a mask."""
    if detection.mask_crop is not None:
        if detection.mask_crop.shape != (res, res):
            raise DataError(
                f"{detection.source}: entry {detection.index} field 'masks.npy' is "
                f"{detection.mask_crop.shape[1]} px square; the crops are {res} px"
            )
        return detection.mask_crop
    full = detection.mask()
    if full is None:
        return None
    if full.shape != (image_size[1], image_size[0]):
        raise DataError(
            f"{detection.source}: entry {detection.index} field 'segmentation' is "
            f"{full.shape[1]} x {full.shape[0]} px, the image {image_size[0]} x {image_size[1]}"
        )
    return _warp(full.astype(np.uint8) * 255, A, res, nearest=False)


def _same_size(img: np.ndarray, rgb: np.ndarray, scene: Scene, what: str, im_id: int) -> None:
    """DataError unless ``img`` has the RGB image's height and width."""
    if img.shape[:2] != rgb.shape[:2]:
        raise DataError(
            f"{scene.path}: image {im_id}: the {what} image is {img.shape[1]}x{img.shape[0]} px, "
            f"the rgb image {rgb.shape[1]}x{rgb.shape[0]} px; they must be the same size"
        )


def make_crop_set(
    dataset: BopDataset,
    instance: LinkedInstance,
    res: int = 224,
    pad: float = 1.2,
    with_gt: bool = True,
    interpolation: str = "nearest",
    geometry: str = "reference",
) -> CropSet:
    """Linked crops of one instance in every view of its group where it is visible
    (``interpolation``, ``geometry``: see :func:`make_crop_view`)."""
    scene = dataset.scene(instance.scene_id)
    opts = dict(res=res, pad=pad, with_gt=with_gt, interpolation=interpolation, geometry=geometry)
    views = [make_crop_view(scene, im_id, instance.gt_id, **opts) for im_id in instance.im_ids]
    world_T_obj = None
    if with_gt:
        world_T_obj = views[0].world_T_cam @ views[0].cam_T_obj
    return CropSet(
        scene_id=instance.scene_id,
        group_id=instance.group_id,
        gt_id=instance.gt_id,
        obj_id=instance.obj_id,
        views=views,
        world_T_obj=world_T_obj,
    )


def select_instance(
    dataset: BopDataset,
    scene_id: int,
    group: int | None = None,
    obj_id: int | None = None,
    instance: int | None = None,
    n_views: int = 4,
    min_views: int = 2,
) -> tuple[ViewGroup, LinkedInstance]:
    """Pick a group and a linked instance of a scene.

    Defaults: the first group with ``n_views`` views and, in it, the first instance
    seen in at least ``min_views`` views. ``obj_id`` picks the first instance of that
    object; ``instance`` picks by GT index.
    """
    groups = scene_groups(dataset, scene_id, n_views=n_views)
    if group is None:
        full = [g for g in groups if len(g.im_ids) == n_views]
        chosen = (full or groups)[0]
    else:
        if not 0 <= group < len(groups):
            raise DataError(
                f"scene {int(scene_id):06d} has {len(groups)} groups of up to {n_views} views; "
                f"no group {group}"
            )
        chosen = groups[group]
    insts = linked_instances(dataset, chosen)
    if instance is not None:
        picked = [i for i in insts if i.gt_id == instance]
        what = f"GT index {instance}"
    elif obj_id is not None:
        dataset.object(obj_id)
        picked = [i for i in insts if i.obj_id == obj_id]
        what = f"object {obj_id}"
    else:
        picked = [i for i in insts if len(i.im_ids) >= min_views] or insts
        what = "any instance"
    if not picked:
        listed = ", ".join(f"GT {i.gt_id} (obj {i.obj_id}, {len(i.im_ids)} views)" for i in insts)
        raise DataError(
            f"scene {int(scene_id):06d} group {chosen.group_id} has no visible {what} "
            f"(it has: {listed or 'none'})"
        )
    return chosen, picked[0]


def gt_crop_set(
    dataset: BopDataset,
    scene_id: int,
    group: int | None = None,
    obj_id: int | None = None,
    instance: int | None = None,
    res: int = 224,
    n_views: int = 4,
    interpolation: str = "nearest",
    geometry: str = "reference",
) -> CropSet:
    """The linked multi-view GT crop set for one instance of a scene (see ``select_instance``;
    ``interpolation``, ``geometry``: see :func:`make_crop_view`)."""
    _, inst = select_instance(dataset, scene_id, group, obj_id, instance, n_views)
    return make_crop_set(dataset, inst, res=res, interpolation=interpolation, geometry=geometry)
