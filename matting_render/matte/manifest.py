"""Schema of a frame folder's manifest.json (docs/FORMATS.md): every field checked before a frame is read, so a
bad manifest is one line naming the field (`frames[3].file: ...`), never a KeyError or TypeError mid-decode."""
from __future__ import annotations

from ..validation import boolean, choice, err, number, string

REQUIRED = ("width", "height", "roi", "code", "packed", "frames", "white")
OPTIONAL_FILES = ("mask", "rho", "rho_reference")


def check_manifest(man, path) -> dict:
    """Return `man` if it follows the frame-folder schema, else raise InputError(path, "field: problem")."""
    if not isinstance(man, dict):
        raise err(path, "", f"expected a JSON object, got {type(man).__name__}")
    for key in REQUIRED:
        if key not in man:
            raise err(path, "", f"manifest lacks '{key}'")
    width = number(path, "width", man["width"], int, 1)
    height = number(path, "height", man["height"], int, 1)
    _check_roi(path, man["roi"], width, height)
    _check_code(path, man["code"])
    packed = boolean(path, "packed", man["packed"])
    captures = number(path, "captures", man.get("captures", 1), int, 1)
    frames = man["frames"]
    if not isinstance(frames, list) or not frames:
        raise err(path, "frames", f"expected a non-empty list of frame entries, got {frames!r:.60}")
    for i, fr in enumerate(frames):
        _check_frame(path, f"frames[{i}]", fr, packed, captures)
    _check_files(path, "white", man["white"], captures)
    if man.get("black") is not None:
        _check_files(path, "black", man["black"], captures)
    for key in OPTIONAL_FILES:
        if man.get(key) is not None:
            string(path, key, man[key], nonempty=True)
    return man


def _check_files(path, where: str, entry, captures: int) -> None:
    """A file name, or a list of `captures` names (repeated captures of one pattern, averaged)."""
    files = entry if isinstance(entry, list) else [entry]
    for k, f in enumerate(files):
        string(path, where + (f"[{k}]" if len(files) > 1 else ""), f, nonempty=True)
    if len(files) not in (1, captures):
        raise err(path, where, f"lists {len(files)} files, captures is {captures}")


def _check_roi(path, roi, width: int, height: int) -> None:
    if not isinstance(roi, list) or len(roi) != 4:
        raise err(path, "roi", f"expected [x0, y0, x1, y1], got {roi!r:.60}")
    x0, y0, x1, y1 = (number(path, "roi", v, int) for v in roi)
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise err(path, "roi", f"[{x0}, {y0}, {x1}, {y1}] is not a non-empty box inside the {width}x{height} image")


def _check_code(path, code) -> None:
    from .graycode import CodeSpace

    if not isinstance(code, dict):
        raise err(path, "code", f"expected an object with width, height, subpixel, margin, kind, got {code!r:.60}")
    for key in ("width", "height"):
        if key not in code:
            raise err(path, "code", f"lacks '{key}'")
        number(path, f"code.{key}", code[key], int, 1)
    number(path, "code.subpixel", code.get("subpixel", 1), int, 1)
    number(path, "code.margin", code.get("margin", 0), int, 0)
    choice(path, "code.kind", code.get("kind", "gray"), ("gray", "binary"))
    CodeSpace.from_dict(code)


def _check_frame(path, where: str, fr, packed: bool, captures: int) -> None:
    if not isinstance(fr, dict):
        raise err(path, where, f"expected an object with 'file' and 'patterns', got {fr!r:.60}")
    if "file" not in fr:
        raise err(path, where, "lacks 'file'")
    _check_files(path, f"{where}.file", fr["file"], captures)
    pats = fr.get("patterns")
    if not isinstance(pats, list) or not pats or len(pats) > (3 if packed else 1):
        raise err(path, f"{where}.patterns", f"expected {'1 to 3' if packed else 'one'} [axis, bit, inverse] "
                                             f"entries, got {pats!r:.60}")
    for k, p in enumerate(pats):
        w = f"{where}.patterns[{k}]"
        if not isinstance(p, list) or len(p) != 3:
            raise err(path, w, f"expected [axis, bit, inverse], got {p!r:.60}")
        choice(path, w + "[0]", p[0], ("x", "y"))
        number(path, w + "[1]", p[1], int, 0)
        choice(path, w + "[2]", p[2], (0, 1))
