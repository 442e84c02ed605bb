"""Former home of the rerun recording; kept so that older imports keep working.

Everything lives in :mod:`episurf_viz.rerun` now (a renderer of :mod:`episurf_viz.view`).
"""

from __future__ import annotations

from episurf_viz.rerun import *  # noqa: F403
from episurf_viz.rerun import __all__  # noqa: F401
