"""Flat dataclass configs that round-trip through plain dicts (JSON, checkpoints)."""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any, ClassVar, TypeVar

from core.errors import DataError

C = TypeVar("C", bound="PlainConfig")


class PlainConfig:
    """Mixin for ``@dataclass`` configs of numbers, strings, bools and tuples.

    ``to_dict`` stores tuples as lists (as JSON would); ``from_dict`` turns lists back
    into tuples and names any unknown key (``KIND`` says what the parameters are).
    """

    KIND: ClassVar[str] = "parameter"

    def to_dict(self) -> dict[str, Any]:
        return {k: _lists(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls: type[C], d: dict[str, Any]) -> C:
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise DataError(f"unknown {cls.KIND}s: {', '.join(unknown)}")
        return cls(**{k: _tuples(v) for k, v in d.items()})


def _lists(v: Any) -> Any:
    """Tuples (nested too) as lists, as JSON stores them."""
    return [_lists(x) for x in v] if isinstance(v, (tuple, list)) else v


def _tuples(v: Any) -> Any:
    """Lists (nested too) back to tuples."""
    return tuple(_tuples(x) for x in v) if isinstance(v, (tuple, list)) else v
