"""Reading a frame folder: its manifest and every frame file it names (EXR renders, 8/16-bit photos), as float
arrays of one size (formats: docs/FORMATS.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import read_exr, read_image, read_json, to_unit_float
from .manifest import check_manifest

LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def capture_files(man: dict, entry, what: str) -> list[str]:
    """File names of one frame entry ('file' of a frame, 'white', 'black'): a name, or a list of `captures` names
    (repeated captures of the same pattern, averaged; docs/FORMATS.md)."""
    where = man.get("_path", "manifest.json")
    n = man.get("captures", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(where, f"captures: expected an integer >= 1, got {n!r}")
    names = [entry] if isinstance(entry, str) else entry
    if not isinstance(names, list) or len(names) not in (1, n) or not all(isinstance(x, str) for x in names):
        raise InputError(where, f"{what}: expected a file name or a list of {n} (captures), got {entry!r:.60}")
    return names


def read_frame(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A frame as an HxWx3 float image: render EXR (plain or Blender multilayer) or an 8/16-bit photo."""
    if path.suffix.lower() == ".exr":
        ch = read_exr(path)
        names = {k.rsplit(".", 1)[-1]: k for k in ch if "Combined" in k or "." not in k}
        if {"R", "G", "B"} <= set(names):
            img = np.stack([ch[names[c]] for c in "RGB"], -1)
        elif len(ch) == 1 or "Y" in names:
            img = np.repeat(ch[names.get("Y", next(iter(ch)))][..., None], 3, -1)
        else:
            raise InputError(path, f"expected R, G, B or Y channels, found {sorted(ch)}")
    else:
        img = to_unit_float(read_image(path))
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
    if img.shape[:2] != shape:
        raise InputError(path, f"frame is {img.shape[1]}x{img.shape[0]}, manifest says {shape[1]}x{shape[0]}")
    return img


def read_single(path: Path, shape) -> np.ndarray:
    img = read_frame(path, shape)
    return img @ LUMA


def load_frame_folder(folder) -> tuple[dict, dict[str, np.ndarray], tuple[int, int]]:
    """manifest.json (checked) and every frame it names, as roi-sized float images."""
    folder = Path(folder)
    man_path = folder / "manifest.json"
    if not man_path.is_file():
        raise InputError(man_path, "no manifest.json in the frame folder")
    man = check_manifest(read_json(man_path), man_path)
    man["_path"] = str(man_path)
    x0, y0, x1, y1 = man["roi"]
    shape = (y1 - y0, x1 - x0)
    return man, {n: read_frame(folder / n, shape) for n in frame_files(man)}, shape


def frame_files(man: dict) -> list[str]:
    """Every file the pattern, white and black entries name (all captures of each)."""
    entries = [(f"frames[{i}].file", f["file"]) for i, f in enumerate(man["frames"])] + [("white", man["white"])]
    entries += [("black", man["black"])] if man.get("black") else []
    return [n for what, e in entries for n in capture_files(man, e, what)]
