"""Errors raised for bad user input (one clear line, never a deep traceback)."""

from __future__ import annotations


class DataError(ValueError):
    """Bad or missing input data: the message names the path, the field and what was expected."""


class SetupError(DataError):
    """The installed environment cannot do what was asked (e.g. a dependency of another version)."""
