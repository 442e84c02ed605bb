"""Former home of the rerun recording; kept so that older imports keep working.

Everything lives in :mod:`episurf_viz.rerun` now (a renderer of :mod:`episurf_viz.view`).
"""

from __future__ import annotations

from episurf_viz.rerun import (
    RerunServer,
    check_recording,
    free_port,
    port_free,
    recording_id,
    rerun_binary,
    serve_recording,
    write_recording,
)

__all__ = [
    "RerunServer",
    "check_recording",
    "free_port",
    "port_free",
    "recording_id",
    "rerun_binary",
    "serve_recording",
    "write_recording",
]
