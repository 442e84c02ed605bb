"""EpiSurfEmb estimator library: BOP data, multi-view crops, the estimator and its trace.

`core` knows nothing of any viewer; viewers consume the trace it emits.
"""

__version__ = "0.1.0"
