"""Blender jobs: calibration views (`MatteView`) and dataset scene images (`SceneImage`), run by headless Blender.

`render_calibration` writes, per view, a frame folder (see docs/FORMATS.md) that `decode.decode_folder` turns
into flow / valid / rho / mask. Blender runs as a subprocess (`blender_scripts/SCRIPT.py`), one process for a
whole list of views or images, so its start-up and scene build are paid once.

Job JSON: {"views" or "images": [dataclasses.asdict(job), ...], "threads": N, "device": D, "result_path": PATH}
(D: "cpu", "cuda" or "optix", resolved by `devices.choose_device`; bcommon.apply_device sets it). The scripts
rebuild each entry with `from_dict` into the same dataclass, so every default lives here. Bad input inside Blender
comes back in the result file as {"error": {"path": ..., "problem": ...}} and is raised here as `InputError`.
This module imports neither bpy nor torch: the Blender scripts import it.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..matte.recipe import RHO_ESTIMATORS, MatteRecipe
from ..scenes.records import Distractor, Light, Tabletop  # the sampler's records travel to Blender as they are
from .normals import CREASE_DEG, warn_once

REPO = Path(__file__).resolve().parents[2]
# Two Blender processes at once by default (render, annotate): while one chunk's views are decoded and written
# (Python, one core), the other chunk's Cycles renders use every core. Measured at TOD resolution on 2 cores:
# 2.77 s a view against 3.20 s with one process (docs/RENDERING.md).
DEFAULT_WORKERS = 2
# the checkout's blender_scripts/, else the copy an installed package carries (pyproject's package-dir)
BLENDER_SCRIPTS = next(p for p in (REPO / "blender_scripts", REPO / "matting_render" / "blender_scripts")
                       if p.is_dir() or p.parent.name == "matting_render")


@dataclass
class MatteView:
    """One calibration view: a mesh (PLY/OBJ, mm) posed model-to-camera (OpenCV, mm) in front of the screen."""

    mesh_path: str
    R: list            # 3x3 rotation, model -> camera
    t: list            # 3 translation, mm
    K: list            # 3x3 intrinsics (BOP cam_K)
    width: int
    height: int
    out_dir: str       # frame folder written here (frames + manifest.json)
    screen_depth: float  # mm, camera z of the screen plane
    ior: float = 1.5
    recipe: MatteRecipe = MatteRecipe()   # the dataset's or annotation's matte settings, whole
    crease_deg: float = CREASE_DEG  # shading normals split where faces meet at more (matting_render.render.normals)
    # the published recipe's knobs (bench/render_matte.py); every dataset renders with these defaults
    packed: bool = True
    roi_margin: int = 4   # px around the projected mesh box
    full_frame: bool = False  # render the whole image instead of the ROI (bench of the published recipe)
    code_bsdf: str = "refraction"  # "refraction" (deterministic, 1 spp) or "glass"
    code_samples: int = 1
    code_kind: str = "gray"        # "binary" only to reproduce the published recipe
    inverse: bool = True           # render each pattern's inverse (the published recipe does not)
    roughness: float = 0.0         # glass roughness (the published recipe uses 0.05)
    max_bounces: int = 32
    screen_images: list = field(default_factory=list)  # images shown on the screen, one extra frame each
    seed: int = 0                  # Cycles' sampling seed (bench/device_check.py: a second seed, the noise floor)


@dataclass
class SceneObject:
    """A glass instance of a scene image: mesh (mm) posed model-to-camera (OpenCV, mm)."""

    mesh_path: str
    R: list
    t: list
    ior: float
    crease_deg: float = CREASE_DEG  # as MatteView's


@dataclass
class SceneImage:
    """One dataset image of `blender_scripts/render_scene.py`: glass objects and distractors in front of the
    background image shown on the calibration screen; writes `out_dir/raw.npz`."""

    out_dir: str
    K: list
    width: int
    height: int
    screen_depth: float   # mm, camera z of the background screen
    background: str       # 8-bit image, width x height
    world_color: list
    world_strength: float
    rgb_samples: int
    denoise: bool
    objects: list[SceneObject]
    lights: list[Light] = field(default_factory=list)
    distractors: list[Distractor] = field(default_factory=list)
    margin: int = 0       # code-space margin (px) the screen extends beyond the image
    seed: int = 0         # Cycles seed of the RGB render
    max_bounces: int = 16
    denoise_quality: str = "high"     # OpenImageDenoise: high | balanced | fast
    tabletop: Tabletop | None = None   # set: bodies on a table under a sky, no screen (background unused)


def from_dict(cls, data, where: str | None = None):
    """Rebuild dataclass `cls` from `dataclasses.asdict` output read back from JSON: nested dataclasses (and lists
    of them) are rebuilt, int / float / bool fields take their type, unknown or missing keys are an InputError."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise InputError(where, f"expected a {cls.__name__} object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(where, f"unknown {cls.__name__} keys: {', '.join(unknown)}")
    missing = [n for n, f in fields.items() if n not in data
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise InputError(where, f"missing {cls.__name__} keys: {', '.join(missing)}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _field_value(hints[k], v, f"{where}.{k}") for k, v in data.items()})


def _field_value(tp, value, where: str):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):     # X | None
        if value is None:
            return None
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if typing.get_origin(tp) is list and dataclasses.is_dataclass(typing.get_args(tp)[0]):
        if not isinstance(value, list):
            raise InputError(where, f"expected a list, got {type(value).__name__}")
        return [from_dict(typing.get_args(tp)[0], x, f"{where}[{i}]") for i, x in enumerate(value)]
    if tp in (int, float, bool):   # JSON gives ints for whole floats; nothing else is converted
        ok = isinstance(value, bool) if tp is bool else (
            isinstance(value, int) and not isinstance(value, bool) if tp is int
            else isinstance(value, (int, float)) and not isinstance(value, bool))
        if not ok:
            raise InputError(where, f"expected {tp.__name__}, got {value!r}")
        return tp(value)
    return value


# Several GPUs: the ids the Blender workers share out (devices.choose_device sets them) and each worker thread's
# slot (work.run_chunks sets it); a worker's process gets GPU slot % len as its CUDA_VISIBLE_DEVICES.
_GPUS: list[str] = []
_WORKER = threading.local()


def share_gpus(ids: list[str]) -> None:
    global _GPUS
    _GPUS = list(ids)


def set_worker(slot: int) -> None:
    _WORKER.index = slot


def worker_gpu(device: str) -> str | None:
    """This worker's GPU, round robin by slot; None on the CPU or one GPU (the process sees what we see)."""
    if device == "cpu" or len(_GPUS) < 2:
        return None
    return _GPUS[getattr(_WORKER, "index", 0) % len(_GPUS)]


@contextlib.contextmanager
def _job_folder(work_dir):
    if work_dir is None:
        with tempfile.TemporaryDirectory(prefix="mr_job_") as tmp:
            yield Path(tmp)
    else:
        Path(work_dir).mkdir(parents=True, exist_ok=True)
        yield Path(work_dir)


def run_blender_script(script: str, job: dict, threads: int = 0, quiet: bool = True, work_dir=None,
                       device: str = "cpu") -> dict:
    """Run `blender_scripts/<script>` on a JSON job in a fresh Python with bpy; return its JSON result.
    The job and result files go to `work_dir` (kept there, the caller owns it), else to a temporary folder."""
    with _job_folder(work_dir) as folder:
        stem = Path(script).stem
        job_path, result_path = folder / f"{stem}_job.json", folder / f"{stem}_result.json"
        result_path.unlink(missing_ok=True)  # a stale result must not pass for this run's
        job_path.write_text(json.dumps(dict(job, threads=threads, device=device, result_path=str(result_path))))
        # Blender's own temp folder inside the job folder: a killed run (several workers: a Blender process is
        # always in flight) leaves it where the next run cleans up, not in the system's temp
        blender_tmp = folder / f"{stem}_tmp"
        blender_tmp.mkdir(exist_ok=True)
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   TMPDIR=str(blender_tmp), TEMP=str(blender_tmp), TMP=str(blender_tmp))
        gpu = worker_gpu(device)
        if gpu is not None:   # several GPUs: this worker's own (worker_gpu)
            env["CUDA_VISIBLE_DEVICES"] = gpu
        try:
            proc = subprocess.run(
                [sys.executable, str(BLENDER_SCRIPTS / script), str(job_path)],
                env=env, capture_output=quiet, text=True,
            )
        finally:
            shutil.rmtree(blender_tmp, ignore_errors=True)
        result = json.loads(result_path.read_text()) if result_path.is_file() else {}
        warnings = result.pop("warnings", [])
        for line in warnings if quiet else []:       # Blender printed them itself when not quiet
            warn_once(line)
        if "error" in result:
            raise InputError(result["error"]["path"], result["error"]["problem"])
        if proc.returncode != 0:
            why = _last_line(proc.stderr or proc.stdout)
            free = shutil.disk_usage(folder).free
            if free < 64 * 2 ** 20:   # Blender's own message on a full disk is rarely about the disk
                raise InputError(folder, f"no space left on the device ({free // 1024} KiB free; Blender "
                                         f"stopped with: {why})")
            raise InputError(BLENDER_SCRIPTS / script, f"Blender failed (exit {proc.returncode}): {why}")
        if gpu is not None:
            result["gpu"] = gpu
        return result


def _last_line(log: str | None) -> str:
    """The last non-empty line of a Blender log: the exception that ended it (a full disk, a bad mesh)."""
    lines = [ln.strip() for ln in (log or "").splitlines() if ln.strip()]
    return lines[-1] if lines else "see Blender's output above"


def _check_views(views: list[MatteView]) -> None:
    for v in views:
        if not Path(v.mesh_path).is_file():
            raise InputError(v.mesh_path, "mesh file not found")
        if v.recipe.rho_estimator not in RHO_ESTIMATORS:
            raise InputError(v.out_dir, f"rho_estimator must be 'split' or 'glass', got {v.recipe.rho_estimator!r}")


def render_calibration(views: list[MatteView], threads: int = 0, quiet: bool = True, work_dir=None,
                       device: str = "cpu") -> list[dict]:
    """Render the Gray-code frames of every view (one Blender process). Returns per-view timing info."""
    _check_views(views)
    job = {"views": [dataclasses.asdict(v) for v in views]}
    return run_blender_script("render_calibration.py", job, threads=threads, quiet=quiet,
                              work_dir=work_dir, device=device).get("views", [])


def render_chunk(images: list[SceneImage], views: list[MatteView], threads: int = 0, work_dir=None,
                 device: str = "cpu") -> dict:
    """Scene images (render_scene.py) and calibration views (render_calibration.py) in one Blender process:
    {"images": [per-image info], "views": [per-view info], "blender": version}."""
    _check_views(views)
    job = {"images": [dataclasses.asdict(i) for i in images], "views": [dataclasses.asdict(v) for v in views]}
    return run_blender_script("render_chunk.py", job, threads=threads, work_dir=work_dir, device=device)
