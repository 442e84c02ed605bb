"""Correspondence models: per crop mask logits and query images, per object surface keys."""

from core.models.base import CorrespondenceModel, ModelOutput

__all__ = ["CorrespondenceModel", "ModelOutput"]
