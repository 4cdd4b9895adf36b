"""File I/O in the documented layout: atomic writes, EXR with R/G/B/Y channels, PNG, JSON.

Every writer goes through `atomic_target`: write to a temporary name in the same folder, then rename, so a killed
process never leaves a half-written file under the final name.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError


def _process_umask() -> int:
    """The umask, read without changing it (Linux); elsewhere set-and-restore, once, at import."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates files readable by their owner only; finished files get the usual mode (0666 less the umask).
_UMASK = _process_umask()


@contextlib.contextmanager
def atomic_target(path):
    """Yield a temporary path beside `path` (same suffix); rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename in (None, tmp):   # name the file the user asked for
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
        raise


# atomic_target's temporary: "." + stem + "." + mkstemp's 8 characters + suffix
_TEMPORARY = re.compile(r"\.(?P<stem>.+)\.[a-z0-9_]{8}(?P<suffix>\.[A-Za-z0-9]+)?")


def remove_stale_temporaries(folder) -> list[Path]:
    """Remove the temporaries of atomic_target that a killed process left in `folder` (not its subfolders); call it
    where one process owns the folder (a run starting or resuming). Returns what was removed."""
    folder = Path(folder)
    gone = [p for p in folder.iterdir() if p.is_file() and _TEMPORARY.fullmatch(p.name)] if folder.is_dir() else []
    for p in gone:
        p.unlink(missing_ok=True)
    return gone


@contextlib.contextmanager
def all_or_nothing(folder, unless=None):
    """For a command that writes several files into `folder`: if the block raises, the files and folders it added
    there (and `folder` itself, and its parents, when they were new) are removed, so a refused or failed run leaves
    nothing behind; what was there before stays (each file is written atomically: old or new). `unless`: a path
    whose existence then keeps everything (a training run's first checkpoint: from there on it can --resume)."""
    folder = Path(folder).absolute()
    new_dirs = [p for p in (folder, *folder.parents) if not p.exists()]
    before = set(folder.rglob("*")) if folder.exists() else set()
    try:
        yield folder
    except BaseException:
        if unless is not None and Path(unless).exists():
            raise
        added = set(folder.rglob("*")) - before if folder.exists() else set()
        for p in sorted(added, key=lambda q: len(q.parts), reverse=True):   # deepest first
            with contextlib.suppress(OSError):
                p.rmdir() if p.is_dir() and not p.is_symlink() else p.unlink()
        for p in new_dirs:
            with contextlib.suppress(OSError):
                p.rmdir()
        raise


def write_npz(path, arrays: dict[str, np.ndarray]) -> None:
    """np.savez_compressed into `path` atomically. The zip is closed here, also when a write fails: numpy's own
    leaves it to the garbage collector, whose retry on a full disk prints a traceback after the error line."""
    import zipfile

    with atomic_target(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as z:
        for key, a in arrays.items():
            with z.open(f"{key}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)


def write_json(path, obj, indent: int | None = 2) -> None:
    with atomic_target(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=indent) + "\n")


def read_json(path):
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None


def read_yaml(path, what: str = "file"):
    """The YAML document of file `path`; a missing file ("`what` not found") or invalid YAML (with its line) is an
    InputError."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"{what} not found")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise InputError(path, f"not valid YAML{where}") from None


# ----------------------------------------------------------------------------------------------------- EXR
def write_exr(path, channels: dict[str, np.ndarray]) -> None:
    """Write float32 channels (each HxW) to a ZIP-compressed scanline EXR, atomically.

    Channel names R, G, B, Y (and A) are what OpenEXR, OpenCV and imageio all read.
    """
    import OpenEXR

    chans = {}
    for name, arr in channels.items():
        a = np.ascontiguousarray(np.asarray(arr, dtype=np.float32))
        if a.ndim != 2:
            raise ValueError(f"EXR channel {name} must be 2-D, got shape {a.shape}")
        chans[name] = OpenEXR.Channel(name, a)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_target(path) as tmp:
        with OpenEXR.File(header, chans) as f:
            f.write(str(tmp))


def read_exr(path, check_finite: bool = True) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as float32 HxW arrays, keyed by channel name (layer prefixes kept)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in f.channels().items()}
    except Exception as e:  # OpenEXR raises plain exceptions on truncated or foreign files
        raise InputError(path, f"cannot read EXR ({e})") from None
    if check_finite:
        for name, a in chans.items():
            if not np.isfinite(a).all():
                raise InputError(path, f"channel {name} has {int((~np.isfinite(a)).sum())} NaN/Inf pixels")
    return chans


def write_flow_exr(path, flow: np.ndarray, valid: np.ndarray) -> None:
    """flow HxWx2 (dx, dy) in pixels, valid HxW -> R = dx, G = dy, B = valid; flow forced to 0 where invalid."""
    valid = np.asarray(valid).astype(bool)
    flow = np.where(valid[..., None], flow, 0.0)
    write_exr(path, {"R": flow[..., 0], "G": flow[..., 1], "B": valid.astype(np.float32)})


def read_flow_exr(path) -> tuple[np.ndarray, np.ndarray]:
    ch = read_exr(path)
    missing = {"R", "G", "B"} - set(ch)
    if missing:
        raise InputError(path, f"flow EXR lacks channels {sorted(missing)}")
    return np.stack([ch["R"], ch["G"]], axis=-1), ch["B"] > 0.5


def write_gray_exr(path, img: np.ndarray) -> None:
    """One float channel, named Y."""
    write_exr(path, {"Y": img})


def read_gray_exr(path) -> np.ndarray:
    ch = read_exr(path)
    if "Y" in ch:
        return ch["Y"]
    if len(ch) == 1:
        return next(iter(ch.values()))
    raise InputError(path, f"expected one channel named Y, found {sorted(ch)}")


def write_rgb_exr(path, img: np.ndarray) -> None:
    write_exr(path, {"R": img[..., 0], "G": img[..., 1], "B": img[..., 2]})


# ----------------------------------------------------------------------------------------------------- PNG
def write_png(path, img: np.ndarray, rgb: bool = True) -> None:
    """uint8/uint16 image; colour images are given as RGB and stored as PNG (OpenCV wants BGR)."""
    import cv2

    img = np.asarray(img)
    if img.ndim == 3 and rgb:
        img = img[..., ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))   # encode in memory: a full disk is an OSError
    if not ok:
        raise InputError(path, f"OpenCV cannot encode a {img.dtype} image of shape {img.shape} as PNG")
    with atomic_target(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def read_image(path, rgb: bool = True) -> np.ndarray:
    """Read PNG/JPG/EXR unchanged (8/16-bit or float); colour returned as RGB."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    if path.suffix.lower() == ".exr":
        ch = read_exr(path)
        if {"R", "G", "B"} <= set(ch):
            return np.stack([ch["R"], ch["G"], ch["B"]], axis=-1)
        return read_gray_exr(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot read image")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3 and rgb:
        img = img[..., ::-1]
    return np.ascontiguousarray(img)


def to_unit_float(img: np.ndarray) -> np.ndarray:
    """uint8 / uint16 / float image -> float32 in the file's own scale (8/16-bit divided by their max)."""
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return img.astype(np.float32)


# ---------------------------------------------------------------------------------------------------- meshes
def read_mesh(path, process: bool = False):
    """A PLY/OBJ/STL/OFF file as one trimesh (units as in the file); missing, unreadable or empty -> InputError."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=process)
    except Exception as e:  # trimesh raises many kinds on foreign or broken files
        raise InputError(path, f"cannot read mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(path, "mesh has no faces")
    return mesh
