"""Loading and saving correspondence-model files, safely.

:func:`load_model_file` recognises

- a SurfEmb / EpiSurfEmb PyTorch Lightning checkpoint (a dict with
  ``state_dict`` holding ``cnn.*`` and ``mlps.*`` and ``hyper_parameters``),
  loaded into :class:`core.models.surfemb.SurfEmbModel`;
- a compact-model file (:mod:`core.models.compact`; also the ``model`` entry of
  a training checkpoint of :mod:`core.training`).

Files are read with ``torch.load(weights_only=True)``: only tensors and plain
types, never arbitrary pickled objects. Lightning checkpoints may hold pickled
extras (e.g. an ``argparse.Namespace`` of hyper-parameters); those load only with
``allow_pickle=True``, for files you trust. A state dict that does not match the
model exactly raises :class:`core.errors.DataError` naming the missing and
unexpected keys (the first few of each, and their counts).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from core.errors import DataError


def _first(keys: list[str], n: int = 5) -> str:
    shown = ", ".join(keys[:n])
    return shown + (", ..." if len(keys) > n else "")


def state_dict_mismatch(expected: dict[str, Any], given: dict[str, Any], what: str) -> str | None:
    """A one-line description of missing / unexpected / mis-shaped keys, or None if they match."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    shapes = [
        k
        for k in expected
        if k in given
        and isinstance(given[k], torch.Tensor)
        and tuple(given[k].shape) != tuple(expected[k].shape)
    ]
    not_tensor = [k for k in expected if k in given and not isinstance(given[k], torch.Tensor)]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing keys ({_first(missing)})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected keys ({_first(unexpected)})")
    if shapes:
        shown = ", ".join(
            f"{k} {tuple(given[k].shape)} != {tuple(expected[k].shape)}" for k in shapes[:3]
        )
        parts.append(
            f"{len(shapes)} keys of the wrong shape ({shown}{', ...' if len(shapes) > 3 else ''})"
        )
    if not_tensor:
        parts.append(f"{len(not_tensor)} entries that are not tensors ({_first(not_tensor)})")
    if not parts:
        return None
    return f"{what}: state dict does not match the model: " + "; ".join(parts)


def load_state_strict(model: nn.Module, state: dict[str, Any], what: str = "model") -> None:
    """Load ``state`` into ``model``; DataError on any key or shape mismatch."""
    if not isinstance(state, dict):
        raise DataError(f"{what}: state dict must be a dict, got {type(state).__name__}")
    msg = state_dict_mismatch(model.state_dict(), state, what)
    if msg:
        raise DataError(msg)
    model.load_state_dict(state, strict=True)


def read_file(path: str | Path, allow_pickle: bool = False) -> Any:
    """``torch.load`` a file on the CPU; weights only unless ``allow_pickle``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"model file {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except Exception as e:  # pickle.UnpicklingError, RuntimeError, EOFError, ...
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if not allow_pickle and found:
            raise DataError(
                f"{path}: the file holds pickled Python objects besides tensors (first: "
                f"{found.group(1)}); it was not loaded (weights-only). Pass allow_pickle=True "
                "(CLI: --allow-pickle) only for a file you trust"
            ) from None
        raise DataError(
            f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: {_reason(e)})"
        ) from None


def _reason(e: Exception) -> str:
    """The informative line of a ``torch.load`` error (its weights-only errors are long)."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[0] if lines else "empty or truncated file"


def save_file(obj: Any, path: str | Path) -> None:
    """Atomic ``torch.save`` (write a temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


# --------------------------------------------------------------------------- SurfEmb


def _hparams_dict(hp: Any) -> dict[str, Any]:
    """Lightning stores hyper-parameters as a dict, an AttributeDict or a Namespace."""
    if hp is None:
        return {}
    if isinstance(hp, dict):
        return dict(hp)
    if hasattr(hp, "__dict__"):
        return dict(vars(hp))
    raise DataError(f"hyper_parameters of unexpected type {type(hp).__name__}")


def surfemb_hparams(state: dict[str, Any], hp: dict[str, Any]) -> dict[str, Any]:
    """The SurfEmb model's hyper-parameters: from ``hp`` where given, else from the state dict.

    Values given in ``hp`` must agree with the state dict's shapes (DataError otherwise).
    """
    mlp_ids = {int(k.split(".")[1]) for k in state if k.startswith("mlps.")}
    n_objs = len(mlp_ids)
    last = [k for k in state if k.startswith("cnn.decoder0_conv_last.weight")]
    emb_dim = int(state[last[0]].shape[0]) - 1 if last else None
    w0 = state.get("mlps.0.net.0.linear.weight")
    hidden = int(w0.shape[0]) if isinstance(w0, torch.Tensor) else None
    n_lin = len({k.split(".")[3] for k in state if k.startswith("mlps.0.net.")})
    layers = n_lin - 2 if n_lin >= 2 else None
    n_dec = len({k.split("_")[0] for k in state if k.startswith("cnn.decoder")})
    separate = n_dec > 1 or (n_objs == 1 and n_dec == 1 and hp.get("separate_decoders", True))
    inferred = {
        "n_objs": n_objs or None,
        "emb_dim": emb_dim,
        "mlp_hidden_features": hidden,
        "mlp_hidden_layers": layers,
        "separate_decoders": separate if n_dec else None,
    }
    out = {}
    for k, v in inferred.items():
        given = hp.get(k)
        if given is None and v is None:
            raise DataError(f"SurfEmb checkpoint: cannot tell '{k}' (not in hyper_parameters)")
        if given is not None and v is not None and type(v)(given) != v:
            raise DataError(
                f"SurfEmb checkpoint: hyper_parameters say {k}={given} but the state dict "
                f"has {k}={v}"
            )
        out[k] = v if given is None else type(v if v is not None else given)(given)
    return out


def is_surfemb_state(state: Any) -> bool:
    return isinstance(state, dict) and any(
        isinstance(k, str) and (k.startswith("cnn.") or k.startswith("mlps.")) for k in state
    )


def surfemb_from_dict(
    d: dict[str, Any], dataset=None, obj_ids: list[int] | None = None, device="cpu"
):
    """A :class:`SurfEmbModel` from a Lightning checkpoint dict (or a bare state dict).

    Object ids: SurfEmb's index ``i`` is ``obj_ids[i]``; default the dataset's ids in
    sorted order (they must be as many as the checkpoint's objects).
    """
    from core.models.surfemb import ObjectMap, SurfEmbModel, default_object_map

    state = d["state_dict"] if "state_dict" in d else d
    if not is_surfemb_state(state):
        raise DataError("not a SurfEmb checkpoint: no cnn.* / mlps.* keys in its state dict")
    hp = surfemb_hparams(
        state, _hparams_dict(d.get("hyper_parameters")) if "state_dict" in d else {}
    )
    model = SurfEmbModel(**hp)
    load_state_strict(model, state, what="SurfEmb checkpoint")
    if obj_ids is None and dataset is not None:
        ids = default_object_map(dataset)
        if len(ids) != hp["n_objs"]:
            raise DataError(
                f"the SurfEmb checkpoint has {hp['n_objs']} objects but the dataset has "
                f"{len(ids)} ({', '.join(map(str, ids[:10]))}{', ...' if len(ids) > 10 else ''}); "
                "pass obj_ids to map its objects to dataset ids"
            )
        obj_ids = ids
    if obj_ids is not None:
        if dataset is None:
            raise DataError("mapping SurfEmb objects to ids needs the dataset (its meshes)")
        model.set_objects(ObjectMap.from_dataset(dataset, obj_ids))
    return model.to(device).eval()


# --------------------------------------------------------------------------- any model file


def load_model_file(
    path: str | Path,
    dataset=None,
    device: torch.device | str = "cpu",
    allow_pickle: bool = False,
    obj_ids: list[int] | None = None,
):
    """Load a correspondence model from a file (see the module docstring).

    Args:
        path: a SurfEmb / EpiSurfEmb Lightning checkpoint, a compact-model file or a
            training checkpoint of :mod:`core.training`.
        dataset: the dataset the model serves (object meshes for SurfEmb's key
            normalisation and object-id mapping; checks the compact model's objects).
        device: torch device.
        allow_pickle: allow pickled Python objects in the file (trusted files only).
        obj_ids: SurfEmb only: the dataset object id of each network object index
            (default: the dataset's ids in sorted order).

    Returns:
        a :class:`core.models.base.CorrespondenceModel` in eval mode.
    """
    from core.models.compact import compact_from_dict, is_compact_dict

    d = read_file(path, allow_pickle=allow_pickle)
    if not isinstance(d, dict):
        raise DataError(f"{path}: expected a dict of tensors, got {type(d).__name__}")
    try:
        if d.get("format") == "episurf-viz-train":
            d = d["model"]
        if is_compact_dict(d):
            model = compact_from_dict(d, device)
            if dataset is not None:
                unknown = [o for o in model.objects.obj_ids if o not in dataset.objects]
                if unknown:
                    raise DataError(
                        f"the model was trained on objects {model.objects.obj_ids}; the dataset "
                        f"{dataset.root} lacks {unknown}"
                    )
            return model
        if is_surfemb_state(d.get("state_dict", d)):
            return surfemb_from_dict(d, dataset, obj_ids, device)
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    shown = ", ".join(map(str, list(d)[:8]))
    raise DataError(
        f"{path}: not a SurfEmb checkpoint nor a compact-model file (top-level keys: {shown})"
    )


def save_model_file(model, path: str | Path) -> None:
    """Save a compact model (its dict) or a SurfEmb model (Lightning-style dict)."""
    from core.models.compact import CompactModel
    from core.models.surfemb import SurfEmbModel

    if isinstance(model, CompactModel):
        save_file(model.to_dict(), path)
    elif isinstance(model, SurfEmbModel):
        save_file(model.lightning_dict(), path)
    else:
        raise DataError(f"cannot save a {type(model).__name__}")
