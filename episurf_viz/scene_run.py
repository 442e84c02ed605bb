"""What a debugger shows of one instance: its inputs, read and checked, and a traced run.

Data flows one way: dataset -> crops -> model -> estimator stages -> trace -> sinks
(the rerun recording, the viser scene). :func:`prepare_scene` reads and checks everything a
run needs (the dataset's files of the instance, the model, the crops: a one-line
:class:`~core.errors.DataError` on bad input, before any long work, and the dataset before
torch is imported); :func:`estimate_scene` runs the estimator on it; :func:`run_scene` does
both. Sinks read a :class:`SceneRun` and never call back into the estimator except for
on-demand probes (``run.draw``).
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from core import __version__
from core.data.bop import BopDataset
from core.data.crops import CropSet, make_crop_set, select_instance
from core.data.groups import LinkedInstance, ViewGroup
from core.errors import DataError
from core.trace import MemoryTrace
from episurf_viz.paths import sample_scenes_path
from episurf_viz.versions import dependency_versions

if TYPE_CHECKING:  # torch and the estimator are imported once the inputs are checked
    from core.config import EstimatorConfig
    from core.estimator.estimate import Run
    from core.models.base import CorrespondenceModel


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
        from core.config import preset_name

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
    if path.is_dir():
        raise DataError(f"--model {spec} is a folder; expected a model file or 'oracle'")
    if not path.is_file():
        raise DataError(f"--model {spec}: no such file (use 'oracle' or a checkpoint path)")
    from core.models.checkpoint import load_model_file

    return load_model_file(path, dataset, device=device)


@dataclass
class SceneInputs:
    """One instance's inputs, read and checked by :func:`prepare_scene`.

    Attributes:
        dataset: the dataset; ``scene_id``; ``group``; ``instance``: the linked instance.
        crops: its linked crops; ``model``: the correspondence model, loaded on ``device``;
        ``model_spec``: the resolved ``--model`` value it came from; ``config``: the
        estimator's parameters.
    """

    dataset: BopDataset
    scene_id: int
    group: ViewGroup
    instance: LinkedInstance
    crops: CropSet
    model: CorrespondenceModel
    model_spec: str
    config: EstimatorConfig
    device: str


def prepare_scene(
    scene_id: int | str,
    dataset: str | Path | None = None,
    split: str | None = None,
    group: int | None = None,
    obj_id: int | None = None,
    instance: int | None = None,
    model: str | None = None,
    seed: int = 0,
    device: str = "cpu",
    config: EstimatorConfig | None = None,
    progress: Callable[[str], None] | None = None,
    preset: str = "reference",
) -> SceneInputs:
    """Open the dataset, select an instance, read its files, load the model, build the crops.

    DataError (one line) on the first problem, in that order: the dataset and the
    instance's files (cameras, GT, mesh) before torch is imported, then the device and the
    model (a file is read weights-only), then the crops. ``model``: ``oracle``, a checkpoint
    path, or None for the dataset's default (:func:`resolve_model_spec`); ``split``: the
    dataset's split folder (default: ``test``, ``test_primesense``); ``config``: default
    the preset named ``preset`` with ``seed`` (:func:`core.config.preset_config`);
    ``progress`` is called with ``select instance`` and ``crops``.
    """
    say = progress or (lambda _s: None)
    ds = BopDataset(dataset or sample_scenes_path(), split=split)
    say("select instance")
    grp, inst = select_instance(ds, int(scene_id), group=group, obj_id=obj_id, instance=instance)
    scene = ds.scene(inst.scene_id)
    for im_id in inst.im_ids:
        scene.camera(im_id)
        scene.gt(im_id)
    ds.mesh(inst.obj_id)
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise DataError(f"--device {device}: CUDA is not available on this machine")
    spec = resolve_model_spec(model, ds)
    mdl = load_model(spec, ds, seed=seed, device=device)
    say("crops")
    if config is None:
        from core.config import preset_config

        config = preset_config(preset, seed=seed)
    crops = make_crop_set(ds, inst, **config.crop_options())
    return SceneInputs(
        dataset=ds,
        scene_id=int(scene_id),
        group=grp,
        instance=inst,
        crops=crops,
        model=mdl,
        model_spec=spec,
        config=config,
        device=device,
    )


def estimate_scene(
    inputs: SceneInputs,
    draws: int = 8,
    progress: Callable[[str], None] | None = None,
    command: str | None = None,
) -> SceneRun:
    """Run the estimator on prepared inputs with a full trace (``draws`` draws in full).

    ``progress`` is called with each stage's name; ``command``: the command line recorded
    (default: this process's ``episurf-viz`` arguments)."""
    from core.estimator.estimate import estimate_pose

    trace = MemoryTrace(draws_wanted=draws)
    run = estimate_pose(
        inputs.crops,
        inputs.model,
        inputs.dataset,
        config=inputs.config,
        trace=trace,
        device=inputs.device,
        progress=progress,
    )
    cmd = command or " ".join(shlex.quote(a) for a in ["episurf-viz", *sys.argv[1:]])
    return SceneRun(
        dataset=inputs.dataset,
        scene_id=inputs.scene_id,
        group=inputs.group,
        instance=inputs.instance,
        crops=inputs.crops,
        model=inputs.model,
        model_spec=inputs.model_spec,
        config=inputs.config,
        run=run,
        trace=trace,
        command=cmd,
    )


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
    """:func:`prepare_scene`, then :func:`estimate_scene` (the same arguments)."""
    inputs = prepare_scene(
        scene_id,
        dataset=dataset,
        split=split,
        group=group,
        obj_id=obj_id,
        instance=instance,
        model=model,
        seed=seed,
        device=device,
        config=config,
        progress=progress,
    )
    return estimate_scene(inputs, draws=draws, progress=progress, command=command)
