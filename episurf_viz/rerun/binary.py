"""rerun: the CLI binary shipped in the rerun-sdk wheel, found without importing the SDK."""

from __future__ import annotations

import contextlib
import subprocess
from pathlib import Path

from core.errors import DataError


def rerun_binary() -> Path:
    """The real rerun CLI/viewer binary shipped in the rerun-sdk wheel (not the wrapper)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / "rerun"
    if not exe.is_file():
        raise DataError(f"{exe}: the rerun binary is missing; reinstall rerun-sdk")
    return exe


_analytics_done = False


def disable_analytics() -> None:
    """Run ``rerun analytics disable`` once per process (it has no environment switch)."""
    global _analytics_done
    if _analytics_done:
        return
    _analytics_done = True
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        subprocess.run(
            [str(rerun_binary()), "analytics", "disable"], capture_output=True, timeout=30
        )
