"""episurf-viz: command line and viewers (rerun, viser) for the EpiSurfEmb estimator in `core`."""

from core import __version__

__all__ = ["__version__"]
