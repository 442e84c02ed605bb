"""The seconds a unit of an evaluation spends per part (``--profile``)."""

from __future__ import annotations

import torch

from core.estimator.stages import timed

_CPU = torch.device("cpu")


class Profile:
    """Seconds spent per part of a set's evaluation (``with prof("part"): ...`` adds up)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, part: str):
        return timed(self.seconds, part, _CPU)

    def add(self, part: str, seconds: float) -> None:
        self.seconds[part] = self.seconds.get(part, 0.0) + seconds

    def add_estimate(self, what: str, timings: dict[str, float], total: float) -> None:
        """An estimate's own stage timings as ``what/<stage>`` (the rest as ``what/other``)."""
        for stage, t in timings.items():
            self.add(f"{what}/{stage}", t)
        self.add(f"{what}/other", max(0.0, total - sum(timings.values())))
