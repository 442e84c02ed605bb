"""viser: saving the 3D scene as a standalone HTML page or a ``.viser`` file (the Share
folder); never overwrites a file."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import viser

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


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


def build_gui(dbg: ViserDebugger) -> None:
    gui, g, sr = dbg.server.gui, dbg.gui, dbg.sr
    with gui.add_folder("Share", expand_by_default=False):
        stem = f"episurf_scene_{sr.scene_id:06d}_g{sr.group.group_id}_gt{sr.instance.gt_id}"
        g["save_path"] = gui.add_text("Save to", str(dbg.save_dir / f"{stem}.html"))
        g["save_format"] = gui.add_dropdown("Format", ("html", "viser"), initial_value="html")
        g["save_button"] = gui.add_button("Save scene", icon=viser.Icon.DEVICE_FLOPPY)
        g["save_button"].on_click(lambda _e: save_scene(dbg))
        g["save_info"] = gui.add_markdown("")


def save_scene(dbg: ViserDebugger, path: str | Path | None = None, fmt: str | None = None) -> Path:
    """Save the current 3D scene (not the GUI) as a standalone page or ``.viser`` file.

    Never overwrites: a numeric suffix is added if the file exists. The path written is
    shown in the Share folder and returned.
    """
    with dbg._lock:
        g = dbg.gui
        fmt = fmt or g["save_format"].value
        path = Path(path or g["save_path"].value).expanduser()
        suffix = ".html" if fmt == "html" else ".viser"
        if path.suffix != suffix:
            path = path.with_suffix(suffix)
        ser = dbg.server.get_scene_serializer()
        data = ser.as_html().encode("utf-8") if fmt == "html" else ser.serialize()
    if not path.parent.is_dir():
        g["save_info"].content = f"folder `{path.parent}` does not exist"
        raise FileNotFoundError(f"folder {path.parent} does not exist")
    out = write_new(path, data)
    dbg.last_saved = out
    g["save_info"].content = f"saved `{out}` ({len(data) / 1e6:.1f} MB)"
    return out
