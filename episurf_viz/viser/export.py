"""viser: saving the 3D scene as a standalone HTML page or a ``.viser`` file (the Share
folder); never overwrites a file."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import viser
from viser.infra import StateSerializer

from episurf_viz.viser.context import PanelContext


def unique_path(path: Path) -> Path:
    """``path`` if it does not exist, else the first free ``stem_1.ext``, ``stem_2.ext``, ..."""
    path = Path(path)
    if not path.exists():
        return path
    i = 1
    while True:
        cand = path.with_name(f"{path.stem}_{i}{path.suffix}")
        if not cand.exists():
            return cand
        i += 1


def write_new(path: Path, data: bytes) -> Path:
    """Write ``data`` to a new file at ``path`` or a suffixed free name; never overwrites."""
    path = Path(path)
    while True:
        target = unique_path(path)
        try:
            with open(target, "xb") as f:  # exclusive create: a race cannot overwrite
                f.write(data)
            return target
        except FileExistsError:
            continue


@dataclass
class ShareHandles:
    """The Share folder: target path, format, the save button and what was written."""

    path: viser.GuiTextHandle
    format: viser.GuiDropdownHandle
    button: viser.GuiButtonHandle
    info: viser.GuiMarkdownHandle


class SharePanel:
    """The Share folder. ``serializer()`` records the scene (``server.get_scene_serializer``).

    Attributes:
        last_saved: path of the last file written (None before the first).
    """

    FORMATS = ("html", "viser")

    def __init__(
        self, ctx: PanelContext, default_path: Path, serializer: Callable[[], StateSerializer]
    ):
        self.ctx, self._serializer = ctx, serializer
        self.last_saved: Path | None = None
        gui = ctx.gui
        with gui.add_folder("Share", expand_by_default=False):
            self.handles = ShareHandles(
                path=gui.add_text("Save to", str(default_path)),
                format=gui.add_dropdown("Format", self.FORMATS, initial_value="html"),
                button=gui.add_button("Save scene", icon=viser.Icon.DEVICE_FLOPPY),
                info=gui.add_markdown(""),
            )
        self.handles.button.on_click(lambda _e: self.save())

    def save(self, path: str | Path | None = None, fmt: str | None = None) -> Path:
        """Save the current 3D scene (not the GUI) as a standalone page or ``.viser`` file.

        Never overwrites: a numeric suffix is added if the file exists. The path written is
        shown in the Share folder and returned (FileNotFoundError if its folder is missing).
        """
        h = self.handles
        with self.ctx.guard.held():
            fmt = fmt or h.format.value
            path = Path(path or h.path.value).expanduser()
            suffix = ".html" if fmt == "html" else ".viser"
            if path.suffix != suffix:
                path = path.with_suffix(suffix)
            ser = self._serializer()
            data = ser.as_html().encode("utf-8") if fmt == "html" else ser.serialize()
        if not path.parent.is_dir():
            h.info.content = f"folder `{path.parent}` does not exist"
            raise FileNotFoundError(f"folder {path.parent} does not exist")
        out = write_new(path, data)
        self.last_saved = out
        h.info.content = f"saved `{out}` ({len(data) / 1e6:.1f} MB)"
        return out
