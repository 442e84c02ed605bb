"""rerun: every entity path and timeline name the recording uses, named once.

The stage loggers write to these paths and the blueprint (:mod:`.blueprint`) shows them;
what each holds is listed in the package docstring (:mod:`episurf_viz.rerun`). Paths are
relative to rerun's root (no leading ``/``; the files read back name them ``/world/...``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

# timelines (sequence), one per traced stage
TIMELINE_DRAW = "draw"
TIMELINE_TRIPLET = "triplet"
TIMELINE_HYPOTHESIS = "hypothesis"
TIMELINE_REFINE = "refine_iter"
TIMELINES = (TIMELINE_DRAW, TIMELINE_TRIPLET, TIMELINE_HYPOTHESIS, TIMELINE_REFINE)


def mesh_of(path: str) -> str:
    """The Mesh3D child of a Transform3D entity (the mesh drawn at that pose)."""
    return f"{path}/mesh"


WORLD = "world"
CAMS = f"{WORLD}/cams"

# the objects: GT and estimate (static)
GT = f"{WORLD}/gt"
GT_MESH = mesh_of(GT)
ESTIMATE = f"{WORLD}/estimate"
ESTIMATE_MESH = mesh_of(ESTIMATE)
CORR = f"{WORLD}/corr"

# stages 1-3, one draw per step of the draw timeline
DRAW = f"{WORLD}/draw"
DRAW_SURFACE = f"{DRAW}/surface"
DRAW_P_C = f"{DRAW_SURFACE}/p_c"
DRAW_C = f"{DRAW_SURFACE}/c"
DRAW_RAY1 = f"{DRAW}/ray1"
DRAW_RAY2 = f"{DRAW}/ray2"
DRAW_X = f"{DRAW}/x"

# stage 4
TRIPLET = f"{WORLD}/triplet"
TRIPLET_X = f"{TRIPLET}/x"
TRIPLET_C_POSE = f"{TRIPLET}/c_pose"
TRIPLET_C_GT = f"{TRIPLET}/c_gt"
TRIPLET_POSE = f"{TRIPLET}/pose"
TRIPLET_POSE_MESH = mesh_of(TRIPLET_POSE)

# stages 5 and 6: a pose per step and its ghost mesh
HYPOTHESIS = f"{WORLD}/hypothesis"
HYPOTHESIS_MESH = mesh_of(HYPOTHESIS)
REFINE = f"{WORLD}/refine"
REFINE_MESH = mesh_of(REFINE)

# the Detections stage of a linked-set run (static): each group image with its detection
# boxes and the set's projected boxes, each member's single-view estimate (a ghost), the
# set's links, and why each unlinked detection stayed alone
DETECTIONS = f"{WORLD}/detections"
DETECTION_LINKS = f"{DETECTIONS}/links"
INFO_DETECTIONS = "info/detections"


@dataclass(frozen=True)
class DetectionImagePaths:
    """The entities of group image ``i`` in the Detections stage: its camera, its pinhole
    (full image), the image, the detection boxes and the set's projected box."""

    cam: str
    image: str
    rgb: str
    boxes: str
    projected: str


def detection_image(index: int) -> DetectionImagePaths:
    """The entity paths of group image ``index`` (``world/detections/v{index}/...``)."""
    cam = f"{DETECTIONS}/v{index}"
    image = f"{cam}/image"
    return DetectionImagePaths(cam, image, f"{image}/rgb", f"{image}/boxes", f"{image}/projected")


def detection_ghost(position: int) -> str:
    """The ghost (Transform3D; its mesh at :func:`mesh_of`) of the detection at ``position``
    in the view model's boxes."""
    return f"{DETECTIONS}/ghost_{position}"


# plots
PLOTS = "plots"
PLOT_DRAW_P_U2 = f"{PLOTS}/draw/p_u2"
PLOT_TRIPLET_SNR = f"{PLOTS}/triplet/snr"
PLOT_TRIPLET_POSE_ERR = f"{PLOTS}/triplet/pose_err_mm"
PLOT_HYPOTHESIS_SCORE = f"{PLOTS}/hypothesis/score"
#: the score terms plotted under :data:`PLOT_HYPOTHESIS_SCORE`, one series each
SCORE_TERMS = ("total", "mask", "corr")
PLOT_HYPOTHESIS_POSE_ERR = f"{PLOTS}/hypothesis/pose_err_mm"
PLOT_REFINE_OBJECTIVE = f"{PLOTS}/refine/objective"
PLOT_REFINE_POSE_ERR = f"{PLOTS}/refine/pose_err_mm"

# text
INFO = "info"
INFO_SUMMARY = f"{INFO}/summary"
INFO_CONFIG = f"{INFO}/config"
INFO_HYPOTHESIS = f"{INFO}/hypothesis"


def hypothesis_score(term: str) -> str:
    """The series of one score term (one of :data:`SCORE_TERMS`)."""
    return f"{PLOT_HYPOTHESIS_SCORE}/{term}"


@dataclass(frozen=True)
class ViewPaths:
    """The entities of one view ``v{i}`` of the crop set: the camera, its crop (a pinhole
    with the crop, the mask and the draws' 2D overlays) and its full image."""

    cam: str
    crop: str
    crop_rgb: str
    crop_mask: str
    u1_all: str
    u1: str
    epiline: str
    p_u2: str
    u2: str
    full: str
    full_rgb: str
    crop_box: str


def view(index: int) -> ViewPaths:
    """The entity paths of view ``index`` (``world/cams/v{index}/...``)."""
    cam = f"{CAMS}/v{index}"
    crop = f"{cam}/crop"
    full = f"{cam}/full"
    return ViewPaths(
        cam=cam,
        crop=crop,
        crop_rgb=f"{crop}/rgb",
        crop_mask=f"{crop}/mask",
        u1_all=f"{crop}/u1_all",
        u1=f"{crop}/u1",
        epiline=f"{crop}/epiline",
        p_u2=f"{crop}/p_u2",
        u2=f"{crop}/u2",
        full=full,
        full_rgb=f"{full}/rgb",
        crop_box=f"{full}/crop_box",
    )


def written_paths(n_views: int) -> set[str]:
    """Every entity path the loggers write for a run over ``n_views`` views with GT, every
    stage traced and a mask model (without GT ``GT``, ``GT_MESH``, ``TRIPLET_C_GT`` and the
    pose-error plots are left out)."""
    per_view = {getattr(view(i), f.name) for i in range(n_views) for f in fields(ViewPaths)}
    return per_view | {
        WORLD,
        GT,
        GT_MESH,
        ESTIMATE,
        ESTIMATE_MESH,
        CORR,
        DRAW_SURFACE,
        DRAW_P_C,
        DRAW_C,
        DRAW_RAY1,
        DRAW_RAY2,
        DRAW_X,
        TRIPLET_X,
        TRIPLET_C_POSE,
        TRIPLET_C_GT,
        TRIPLET_POSE,
        TRIPLET_POSE_MESH,
        HYPOTHESIS,
        HYPOTHESIS_MESH,
        REFINE,
        REFINE_MESH,
        PLOT_DRAW_P_U2,
        PLOT_TRIPLET_SNR,
        PLOT_TRIPLET_POSE_ERR,
        *(hypothesis_score(term) for term in SCORE_TERMS),
        PLOT_HYPOTHESIS_POSE_ERR,
        PLOT_REFINE_OBJECTIVE,
        PLOT_REFINE_POSE_ERR,
        INFO_SUMMARY,
        INFO_CONFIG,
        INFO_HYPOTHESIS,
    }
