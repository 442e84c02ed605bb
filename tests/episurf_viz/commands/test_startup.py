"""What a command imports before it needs it: ``--help`` and option errors answer without
torch, and the two pages ``scene`` serves first come up on viser and the rerun binary alone."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("torch", "trimesh", "rerun", "numba")


def _imported_after(code: str) -> dict[str, bool]:
    """Which of :data:`HEAVY` a fresh interpreter has imported after running ``code``."""
    probe = f"import sys\n{code}\nprint(' '.join(str(m in sys.modules) for m in {HEAVY!r}))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return dict(zip(HEAVY, (w == "True" for w in out.stdout.split()[-len(HEAVY) :]), strict=True))


def test_help_and_option_errors_import_no_estimator():
    for argv in (["scene", "--help"], ["eval", "--help"], ["scene", "000001", "--seed", "x"]):
        code = (
            "from episurf_viz.cli import main\n"
            "try:\n"
            f"    main({argv!r})\n"
            "except SystemExit as e:\n"
            "    assert e.code in (0, 2), e.code\n"
        )
        assert not any(_imported_after(code).values()), argv


def test_parsing_a_whole_command_imports_no_estimator():
    """argparse converts the string defaults too (``--preset reference``): a served
    ``scene``'s pages start after the parse."""
    code = "from episurf_viz.cli import build_parser\nbuild_parser().parse_args(['scene', '1'])"
    got = _imported_after(code)
    assert not any(got.values()), got


def test_the_first_pages_need_neither_torch_nor_the_rerun_sdk():
    code = (
        "from episurf_viz.viser.progress import ProgressPage\n"
        "from episurf_viz.rerun import serve_live, free_port\n"
    )
    got = _imported_after(code)
    assert not any(got.values()), got
