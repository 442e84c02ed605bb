"""Multi-view groups as CosyPose and EpiSurfEmb formed them, and instances linked across views.

Per scene (scenes in sorted order) the image ids are shuffled with one shared
``numpy.random.RandomState(seed)`` (CosyPose: seed 0) and cut into consecutive
groups of ``n_views``; a 50-image scene gives 12 groups of 4 and one of 2.
Instances are linked across the views of a group by their GT index.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from core.data.bop import BopDataset
from core.errors import DataError


@dataclass(frozen=True)
class ViewGroup:
    """A group of views of one scene. ``group_id`` counts from 0 within the scene."""

    scene_id: int
    group_id: int
    im_ids: tuple[int, ...]


@dataclass(frozen=True)
class LinkedInstance:
    """One object instance of a group, with the views in which it is visible."""

    scene_id: int
    group_id: int
    gt_id: int
    obj_id: int
    im_ids: tuple[int, ...]


def group_image_ids(
    scene_im_ids: Mapping[int, Sequence[int]], n_views: int = 4, seed: int = 0
) -> list[ViewGroup]:
    """Cut each scene's images into groups of ``n_views`` after a seeded shuffle.

    Args:
        scene_im_ids: image ids per scene id.
        n_views: views per group (the last group of a scene may have fewer).
        seed: seed of the one ``RandomState`` shared by all scenes, consumed in scene order.
    """
    if n_views < 1:
        raise DataError(f"n_views must be at least 1, got {n_views}")
    rng = np.random.RandomState(seed)
    groups = []
    for scene_id in sorted(scene_im_ids):
        ids = np.array(sorted(scene_im_ids[scene_id]), dtype=np.int64)
        rng.shuffle(ids)
        for g, start in enumerate(range(0, len(ids), n_views)):
            chunk = tuple(int(i) for i in ids[start : start + n_views])
            groups.append(ViewGroup(scene_id=scene_id, group_id=g, im_ids=chunk))
    return groups


def dataset_groups(dataset: BopDataset, n_views: int = 4, seed: int = 0) -> list[ViewGroup]:
    """The view groups of every scene of a dataset (BOP'19 target images where listed)."""
    targets = dataset.targets
    per_scene = {}
    for sid in dataset.scene_ids:
        ids = dataset.scene(sid).image_ids
        if targets is not None:
            ids = [i for i in ids if (sid, i) in targets]
        per_scene[sid] = ids
    return group_image_ids(per_scene, n_views=n_views, seed=seed)


def scene_groups(dataset: BopDataset, scene_id: int, n_views: int = 4, seed: int = 0):
    """The view groups of one scene (same grouping as over the whole dataset)."""
    dataset.scene(scene_id)  # a clear error for a scene that does not exist
    groups = [g for g in dataset_groups(dataset, n_views, seed) if g.scene_id == int(scene_id)]
    if not groups:
        raise DataError(f"scene {int(scene_id):06d} of {dataset.root} has no images with GT")
    return groups


def linked_instances(
    dataset: BopDataset, group: ViewGroup, min_visib_fract: float = 0.1
) -> list[LinkedInstance]:
    """Instances of a group linked by GT index, each with the views where it is visible.

    An instance counts as visible in a view when its ``visib_fract`` is at least
    ``min_visib_fract`` (BOP'19 targets use 0.1) and, where the dataset lists
    BOP'19 targets, its object is a target of that image. Instances visible in
    no view of the group are left out.
    """
    scene = dataset.scene(group.scene_id)
    targets = dataset.targets
    per_gt: dict[int, tuple[int, list[int]]] = {}
    for im_id in group.im_ids:
        for inst in scene.gt(im_id):
            obj_id, views = per_gt.setdefault(inst.gt_id, (inst.obj_id, []))
            if obj_id != inst.obj_id:
                raise DataError(
                    f"{scene.path / 'scene_gt.json'}: GT index {inst.gt_id} is object {obj_id} in "
                    f"one view and object {inst.obj_id} in image {im_id}; multi-view linking "
                    "needs the same GT order in every view"
                )
            if targets is not None and inst.obj_id not in targets.get((group.scene_id, im_id), ()):
                continue
            fract = inst.visib_fract if inst.visib_fract >= 0 else 1.0
            if fract >= min_visib_fract and fract > 0:
                views.append(im_id)
    return [
        LinkedInstance(group.scene_id, group.group_id, gt_id, obj_id, tuple(views))
        for gt_id, (obj_id, views) in sorted(per_gt.items())
        if views
    ]
