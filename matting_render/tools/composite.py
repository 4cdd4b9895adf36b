"""TOM-Net compositing of a dataset's mattes over new backgrounds, and the `validate` check against Blender.

`composite`: C = (1 - m) B + m rho B(p + flow), B looked up bilinearly with its edge pixels repeated beyond the
border (the screen's texture extension in the renders). `validate` renders each object in Blender in front of the
same background shown on the screen plane (the calibration script's `screen_images`) and compares that render
with the composite of the dataset's matte: PSNR and SSIM inside the object's box.
"""
from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError


def composite(background: np.ndarray, flow: np.ndarray, rho: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """HxWx3 float background, HxWx2 flow (px), HxW rho and mask -> HxWx3 composite (same scale as B)."""
    import cv2

    B = np.asarray(background, np.float32)
    H, W = B.shape[:2]
    if flow.shape[:2] != (H, W):
        raise ValueError(f"matte is {flow.shape[1]}x{flow.shape[0]}, background {W}x{H}")
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    warped = cv2.remap(B, u + flow[..., 0].astype(np.float32), v + flow[..., 1].astype(np.float32),
                       interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    m = np.asarray(mask, np.float32)[..., None]
    return (1 - m) * B + m * np.asarray(rho, np.float32)[..., None] * warped


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(peak * peak / mse)


def ssim(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    """Mean SSIM (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03), averaged over channels."""
    import cv2

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    c1, c2 = (0.01 * peak) ** 2, (0.03 * peak) ** 2
    blur = lambda x: cv2.GaussianBlur(x, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    vals = []
    for ch in range(a.shape[2]):
        x, y = a[..., ch], b[..., ch]
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(s.mean())
    return float(np.mean(vals))


# ------------------------------------------------------------------------------------------ dataset walk
def dataset_instances(dataset) -> list:
    """Every instance of every split (bop.Instance), or one InputError when the dataset has none."""
    from .. import bop

    insts = bop.instances(dataset)
    if not insts:
        raise InputError(dataset, "no rendered images found (SPLIT/SCENE/scene_gt.json)")
    return insts


def load_background(path, width: int, height: int) -> np.ndarray:
    """Background image as float 0..1 RGB, resized (area) to the dataset's image size."""
    import cv2

    from ..io import read_image, to_unit_float

    img = to_unit_float(read_image(path))
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    img = img[..., :3]
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img, dtype=np.float32)


def combined_rgb(path) -> np.ndarray:
    """R, G, B of a (multilayer) Blender EXR: the Combined pass."""
    from ..io import read_exr

    ch = read_exr(path)
    pick = {c: next((k for k in ch if k.split(".")[-1] == c and "Combined" in k), c) for c in "RGB"}
    missing = [c for c, k in pick.items() if k not in ch]
    if missing:
        raise InputError(path, f"no Combined R, G, B channels (found {sorted(ch)})")
    return np.stack([ch[pick[c]] for c in "RGB"], -1)


def calibration_view(dataset, inst, out_dir, rho_samples: int, screen_image):
    """The calibration job that renders instance `inst` alone over `screen_image` shown on its screen."""
    from .. import bop
    from ..matte.recipe import MatteRecipe
    from ..render.jobs import MatteView

    path, where = inst.json_path("scene_rfa"), f"image {inst.im_id} instance {inst.gt_index}"
    rfa = {k: bop.require(inst.rfa, k, path, where) for k in ("screen_depth_mm", "ior", "code")}
    bop.require(rfa["code"], "subpixel", path, where)
    bop.require(rfa["code"], "margin", path, where)
    return MatteView(
        mesh_path=str(bop.model_path(dataset, inst.obj_id)), R=inst.R.tolist(), t=inst.t.tolist(),
        K=inst.K.tolist(), width=inst.width, height=inst.height, out_dir=str(out_dir),
        screen_depth=float(rfa["screen_depth_mm"]), ior=float(rfa["ior"]), screen_images=[str(screen_image)],
        recipe=MatteRecipe(rho_samples=rho_samples, code_subpixel=int(rfa["code"]["subpixel"]),
                           code_margin=int(rfa["code"]["margin"])))


def compare_with_render(inst, frames_dir: Path, background: np.ndarray) -> dict:
    """PSNR / SSIM of the matte's composite over `background` against the Blender render in `frames_dir`, inside
    the object's box (and its mask) within the rendered region."""
    from .. import bop
    from ..io import read_json

    man = read_json(frames_dir / "manifest.json")
    x0, y0, x1, y1 = man["roi"]
    ref = combined_rgb(frames_dir / man["screen_images"][0]["file"])
    m = bop.read_matte(inst)
    C = composite(background, m.flow, m.rho, m.mask)[y0:y1, x0:x1]
    bx, by, bw, bh = bop.require(inst.info, "bbox_obj", inst.json_path("scene_gt_info"),
                                 f"image {inst.im_id} instance {inst.gt_index}")
    sx0, sy0 = max(bx, x0) - x0, max(by, y0) - y0
    sx1, sy1 = min(bx + bw + 1, x1) - x0, min(by + bh + 1, y1) - y0
    a, b = C[sy0:sy1, sx0:sx1], ref[sy0:sy1, sx0:sx1]
    inside = m.mask[y0:y1, x0:x1][sy0:sy1, sx0:sx1]
    return {"split": inst.split, "im_id": inst.im_id, "k": inst.gt_index, "obj_id": inst.obj_id,
            "psnr_box": psnr(a, b), "ssim_box": ssim(a, b),
            "psnr_mask": psnr(a[inside], b[inside]) if inside.any() else float("nan")}


def validate(dataset, background, max_instances: int | None = None, rho_samples: int = 128,
             threads: int = 0, device: str = "auto", progress: bool = True, chunk: int = 4) -> list[dict]:
    """Blender render of each object over `background` vs the composite of its dataset matte; `chunk` views per
    Blender process (the progress bar moves once per process), on `device` (devices.DEVICE_CHOICES)."""
    from ..dataset.work import run_chunks
    from ..io import to_unit_float, write_png
    from ..render.devices import choose_device
    from ..render.jobs import render_calibration

    device = choose_device(device)     # before the first write: a GPU that is not there is one line, exit 2
    dataset = Path(dataset)
    insts = dataset_instances(dataset)[:max_instances]
    B = load_background(background, insts[0].width, insts[0].height)
    tmp = dataset / ".work" / "validate"   # scratch inside the dataset (as render's): a kill leaves no /tmp litter
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        bg8 = (np.clip(B, 0, 1) * 255 + 0.5).astype(np.uint8)   # the screen shows these values exactly
        write_png(tmp / "background.png", bg8)
        views = [calibration_view(dataset, inst, tmp / f"v{j}", rho_samples, tmp / "background.png")
                 for j, inst in enumerate(insts)]
        chunks = [list(range(i, min(i + chunk, len(views)))) for i in range(0, len(views), chunk)]
        run_chunks(lambda js: render_calibration([views[j] for j in js], threads=threads,
                                                 work_dir=tmp / f"jobs{js[0]}", device=device),
                   chunks, 1, "validate", "view", progress)
        return [compare_with_render(inst, tmp / f"v{j}", to_unit_float(bg8)) for j, inst in enumerate(insts)]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        with contextlib.suppress(OSError):
            tmp.parent.rmdir()   # .work, when nothing else is in it
