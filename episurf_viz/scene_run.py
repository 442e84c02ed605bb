"""One debugger session's data: the selected instance's crops, the model, and a traced run.

Data flows one way: dataset -> crops -> model -> estimator stages -> trace -> sinks
(the rerun recording, the viser scene). Sinks read a :class:`SceneRun` and never
call back into the estimator except for on-demand probes (``run.draw``).
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from core import __version__
from core.config import EstimatorConfig, preset_name
from core.data.bop import BopDataset
from core.data.crops import CropSet, make_crop_set, select_instance
from core.data.groups import LinkedInstance, ViewGroup
from core.errors import DataError
from core.estimator.estimate import Run, estimate_pose
from core.models.base import CorrespondenceModel
from core.trace import MemoryTrace
from episurf_viz.paths import sample_scenes_path
from episurf_viz.versions import dependency_versions


@dataclass
class SceneRun:
    """Everything a viewer shows for one instance.

    Attributes:
        dataset: the dataset; ``scene_id``; ``group``; ``instance``: the linked instance.
        crops: its linked crops; ``model``: the correspondence model; ``model_spec``: the
        resolved ``--model`` value it came from (``oracle`` or a file); ``config`` (its
        preset's name: :attr:`preset`).
        run: the estimator run (result, problem for probes); ``trace``: every artifact.
        command: the command line that reproduces this run; ``version``: package version;
        ``versions``: the installed versions of the packages that shape a run
        (:func:`episurf_viz.versions.dependency_versions`), stored in every recording.
    """

    dataset: BopDataset
    scene_id: int
    group: ViewGroup
    instance: LinkedInstance
    crops: CropSet
    model: CorrespondenceModel
    model_spec: str
    config: EstimatorConfig
    run: Run
    trace: MemoryTrace
    command: str
    version: str = __version__
    versions: dict[str, str] = field(default_factory=dependency_versions)

    @property
    def preset(self) -> str:
        """The preset whose parameters ``config`` has (``reference``, ``best``, ``fast``), or
        ``custom`` (:func:`core.config.preset_name`)."""
        return preset_name(self.config)

    @property
    def diameter(self) -> float:
        return self.dataset.object(self.crops.obj_id).diameter


DEFAULT_MODEL_FILE = "correspondence_model.pt"


def resolve_model_spec(spec: str | None, dataset: BopDataset) -> str:
    """The ``--model`` value a run uses: ``spec`` as given, or, when it is None, the
    dataset's own learned model (``<dataset>/correspondence_model.pt``, what
    ``episurf-viz train`` writes by default; the sample scenes ship one) if there is one,
    else ``oracle``."""
    if spec is not None:
        return spec
    own = Path(dataset.root) / DEFAULT_MODEL_FILE
    return str(own) if own.is_file() else "oracle"


def load_model(
    spec: str, dataset: BopDataset, seed: int = 0, device: str = "cpu"
) -> CorrespondenceModel:
    """A correspondence model from a resolved ``--model`` value (:func:`resolve_model_spec`):
    ``oracle`` or a weights file.

    Files: a SurfEmb / EpiSurfEmb Lightning checkpoint or a compact model written by
    ``episurf-viz train`` (loaded weights-only; objects mapped by the dataset's models).
    """
    if spec == "oracle":
        from core.models.oracle import OracleConfig, OracleModel

        return OracleModel(dataset, OracleConfig(seed=seed))
    path = Path(spec)
    if not path.is_file():
        raise DataError(f"--model {spec}: no such file (use 'oracle' or a checkpoint path)")
    from core.models.checkpoint import load_model_file

    return load_model_file(path, dataset, device=device)


def run_scene(
    scene_id: int | str,
    dataset: str | Path | None = None,
    split: str | None = None,
    group: int | None = None,
    obj_id: int | None = None,
    instance: int | None = None,
    model: str | None = None,
    seed: int = 0,
    device: str = "cpu",
    draws: int = 8,
    config: EstimatorConfig | None = None,
    progress: Callable[[str], None] | None = None,
    command: str | None = None,
) -> SceneRun:
    """Select an instance, build its crops, run the estimator with a full trace.

    ``model``: ``oracle``, a checkpoint path, or None for the dataset's default
    (:func:`resolve_model_spec`); ``split``: the dataset's split folder (default: ``test``,
    ``test_primesense``)."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DataError(f"--device {device}: CUDA is not available on this machine")
    say = progress or (lambda _s: None)
    ds = BopDataset(dataset or sample_scenes_path(), split=split)
    say("select instance")
    grp, inst = select_instance(ds, int(scene_id), group=group, obj_id=obj_id, instance=instance)
    say("crops")
    cfg = config or EstimatorConfig(seed=seed)
    crops = make_crop_set(ds, inst, **cfg.crop_options())
    spec = resolve_model_spec(model, ds)
    mdl = load_model(spec, ds, seed=seed, device=device)
    trace = MemoryTrace(draws_wanted=draws)
    run = estimate_pose(crops, mdl, ds, config=cfg, trace=trace, device=device, progress=say)
    cmd = command or " ".join(shlex.quote(a) for a in ["episurf-viz", *sys.argv[1:]])
    return SceneRun(
        dataset=ds,
        scene_id=int(scene_id),
        group=grp,
        instance=inst,
        crops=crops,
        model=mdl,
        model_spec=spec,
        config=cfg,
        run=run,
        trace=trace,
        command=cmd,
    )
