"""The correspondence-model interface the estimator consumes.

A model gives, for V crops of one object, mask logits ``(V, r, r)`` and query
images ``(V, r, r, E)``, and for surface points of that object, keys ``(N, E)``.
The 2D-3D distribution at a pixel ``u`` is ``p(c_i | u) ∝ exp(q_u · k_i)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from core.data.crops import CropView


@dataclass
class ModelOutput:
    """Model outputs for V crops of one object.

    Attributes:
        mask_logits: (V, r, r) float32 logits of the object's (amodal) mask.
        queries: (V, r, r, E) float32 query embeddings.
    """

    mask_logits: torch.Tensor
    queries: torch.Tensor


@runtime_checkable
class CorrespondenceModel(Protocol):
    """What the estimator needs from a correspondence model."""

    name: str
    emb_dim: int
    reads_gt: bool
    """The model reads the crops' GT masks and object coordinates (the oracle); learned
    models see the RGB only, so crops made for them need no GT."""

    def infer(self, views: list[CropView], obj_id: int) -> ModelOutput:
        """Mask logits and queries for crops of object ``obj_id`` (all crops the same size)."""
        ...

    def keys(self, obj_id: int, points_obj: torch.Tensor) -> torch.Tensor:
        """Keys (N, E) for surface points (N, 3) of object ``obj_id`` in its frame, mm."""
        ...
