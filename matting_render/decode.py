"""Decode Gray-code calibration frames into the matte: refractive flow, validity, attenuation rho, mask.

Per pixel and bit: bit = P > inverse(P), trusted only where |P - inverse(P)| is a large enough fraction of
(white - black) (OpenCV structured-light practice). A pixel is valid when every bit of both axes is trusted and the
code lies inside the code space; total internal reflection and rays that miss the screen leave white ~ black and
so come out invalid rather than guessed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from .errors import InputError
from .graycode import CodeSpace, gray_decode
from .io import read_exr, read_image, read_json, to_unit_float

LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass
class Matte:
    """Full-image matte. flow (H, W, 2) px = q - p, 0 where invalid; valid/mask bool; rho in [0, 1]."""

    flow: np.ndarray
    valid: np.ndarray
    rho: np.ndarray
    mask: np.ndarray
    screen: ScreenMap | None = None   # the object-free screen map a photo was decoded with

    @classmethod
    def empty(cls, width: int, height: int) -> Matte:
        return cls(np.zeros((height, width, 2), np.float32), np.ones((height, width), bool),
                   np.ones((height, width), np.float32), np.zeros((height, width), bool))


@dataclass(frozen=True)
class DecodeOptions:
    min_contrast: float = 0.1   # |P - inverse(P)| / (white - black) below this: the bit is not trusted
    min_signal: float = 0.02    # white - black below this (in the frames' unit scale): the pixel sees no screen


def bits_to_int(bits: np.ndarray) -> np.ndarray:
    """(bits, h, w) booleans, most significant first -> integers."""
    weights = (1 << np.arange(bits.shape[0] - 1, -1, -1, dtype=np.int64))[:, None, None]
    return (bits.astype(np.int64) * weights).sum(axis=0)


def decode_codes(pos: np.ndarray, neg: np.ndarray, signal: np.ndarray, min_contrast: float):
    """Gray bits of one axis -> (binary code, trusted). pos/neg/signal: (bits, h, w), most significant first."""
    diff = pos - neg
    trusted = (np.abs(diff) >= min_contrast * signal).all(axis=0)
    return gray_decode(bits_to_int(diff > 0)), trusted


def read_codes(man: dict, frames: dict[str, np.ndarray], opts: DecodeOptions = DecodeOptions()):
    """Frames -> (code space, {"x", "y"}: texel index per roi pixel, trusted: every bit of both axes readable,
    white - black luminance per roi pixel)."""
    cs = CodeSpace.from_dict(man["code"])
    if cs.kind != "gray":
        raise InputError(man.get("_path", "manifest.json"), f"decoder expects Gray codes, manifest says {cs.kind}")
    white = frames[man["white"]]
    black = frames[man["black"]] if man.get("black") else np.zeros_like(white)

    def level(img, ch):  # packed: each pattern has its own channel (and white/black level); else luminance
        return img[..., ch] if man["packed"] else img @ LUMA

    value, signal = {}, {}
    for fr in man["frames"]:
        for ch, (axis, bit, inv) in enumerate(fr["patterns"]):
            value[(axis, int(bit), int(inv))] = level(frames[fr["file"]], ch)
            signal[(axis, int(bit))] = np.maximum(level(white, ch) - level(black, ch), 0.0)
    lum = (white - black) @ LUMA
    trusted = lum >= opts.min_signal
    codes = {}
    for axis, bits, n in (("x", cs.bits_x, cs.cols), ("y", cs.bits_y, cs.rows)):
        order = list(reversed(range(bits)))
        try:
            pos = np.stack([value[(axis, b, 0)] for b in order])
            neg = np.stack([value[(axis, b, 1)] for b in order])
        except KeyError as e:
            raise InputError(man.get("_path", "manifest.json"), f"no frame holds pattern {e.args[0]}") from None
        sig = np.stack([signal[(axis, b)] for b in order])
        codes[axis], ok = decode_codes(pos, neg, sig, opts.min_contrast)
        trusted &= ok & (codes[axis] < n)
    return cs, codes, trusted, lum


def apply_homography(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w


@dataclass
class ScreenMap:
    """Where each screen texel appears in the image without the object (real captures): a homography fitted to
    the object-free decode, plus that decode itself (roi-sized) for the mask and rho."""

    H: np.ndarray            # 3x3, texel index (column, row) -> image pixel (u, v)
    rms_px: float            # residual of the fit over its inliers (texel quantisation included)
    inlier_fraction: float
    codes: dict              # {"x", "y"}: the reference's texel index per roi pixel
    trusted: np.ndarray      # the reference saw a readable screen there
    signal: np.ndarray       # white - black luminance of the reference

    def to_image(self, cx: np.ndarray, cy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return apply_homography(self.H, cx, cy)


def fit_screen_map(man: dict, frames: dict[str, np.ndarray], opts: DecodeOptions = DecodeOptions()) -> ScreenMap:
    """Decode object-free frames and fit texel -> pixel. A flat monitor seen by an undistorted camera is exactly a
    homography; a poor fit (lens distortion, a curved or moving screen) is refused rather than used."""
    import cv2

    where = man.get("_path", "manifest.json")
    _, codes, trusted, lum = read_codes(man, frames, opts)
    x0, y0, x1, y1 = man["roi"]
    v, u = np.mgrid[y0:y1, x0:x1]
    idx = np.flatnonzero(trusted)
    if len(idx) < 100:
        raise InputError(where, f"reference: only {len(idx)} pixels see a readable screen (need 100)")
    idx = idx[:: max(1, len(idx) // 200_000)]
    src = np.stack([codes["x"].ravel()[idx], codes["y"].ravel()[idx]], -1).astype(np.float64)
    dst = np.stack([u.ravel()[idx], v.ravel()[idx]], -1).astype(np.float64)

    def fit_error(H):
        """(pixels per texel, residual per point, inliers: within half a texel diagonal plus a pixel)."""
        scale = float(np.sqrt(abs(np.linalg.det(H[:2, :2] / H[2, 2]))))
        qx, qy = apply_homography(H, src[:, 0], src[:, 1])
        resid = np.hypot(qx - dst[:, 0], qy - dst[:, 1])
        return scale, resid, resid < 1.0 + 0.75 * scale

    # Integer texels make every correspondence off by up to half a texel, which misleads 4-point RANSAC samples:
    # RANSAC only finds a start, then least squares over the points within reach of quantisation refines it.
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0, maxIters=4000, confidence=0.999)
    if H is None:
        raise InputError(where, "reference: no homography maps the screen texels to the image")
    for _ in range(3):
        _, _, inl = fit_error(H)
        H_ls = cv2.findHomography(src[inl], dst[inl], 0)[0] if inl.sum() >= 4 else None
        if H_ls is None:
            break
        H = H_ls
    scale, resid, inl = fit_error(H)
    inlier_fraction = float(inl.mean())
    rms = float(np.sqrt(np.mean(resid[inl] ** 2))) if inl.any() else float("inf")
    # Integer texels alone leave 0.41 texel rms (uniform +-0.5 per axis); allow half a pixel more.
    if inlier_fraction < 0.9 or rms > 0.5 + 0.41 * scale:
        raise InputError(where, f"reference: the screen is not one homography away from the image "
                                f"(rms {rms:.2f} px, {100 * inlier_fraction:.0f} % inliers); undistort the "
                                f"photos first and keep the camera and monitor still")
    return ScreenMap(H, rms, inlier_fraction, codes, trusted, np.maximum(lum, 0.0))


def decode(man: dict, frames: dict[str, np.ndarray], opts: DecodeOptions = DecodeOptions(),
           mask: np.ndarray | None = None, rho: np.ndarray | None = None,
           reference: ScreenMap | None = None) -> Matte:
    """Decode in-memory frames (file name -> roi-sized HxWx3 float image) described by a manifest.

    Without `reference` the code space lies in image pixels (renders: docs/FORMATS.md, "Code space"). With one
    (photos of a monitor), landing points go through the object-free screen map, the mask is where the code
    differs from the reference's by 2 texels or more (or cannot be read), and pixels the reference could not
    read are invalid; rho, unless given, is white - black over the reference's."""
    cs, codes, trusted, lum = read_codes(man, frames, opts)
    W, H = int(man["width"]), int(man["height"])
    x0, y0, x1, y1 = man["roi"]
    v, u = np.mgrid[y0:y1, x0:x1]
    if reference is None:
        qx, qy = cs.landing(codes["x"]), cs.landing(codes["y"])
    else:
        qx, qy = reference.to_image(codes["x"], codes["y"])
    flow_roi = np.stack([qx - u, qy - v], -1).astype(np.float32)

    # Without a silhouette frame (photos), the object is where the code moved or could not be read.
    if mask is None:
        if reference is None:
            mask = ~trusted | (np.abs(flow_roi) > 0.5 / cs.subpixel).any(-1)
        else:
            moved = np.maximum(np.abs(codes["x"] - reference.codes["x"]), np.abs(codes["y"] - reference.codes["y"]))
            mask = reference.trusted & (~trusted | (moved >= 2))
    mask = mask.astype(bool)
    valid_roi = np.where(mask, trusted, True)
    if reference is not None:
        valid_roi &= reference.trusted
    matte = Matte.empty(W, H)
    matte.screen = reference
    if reference is not None:
        matte.valid[:] = False   # outside the roi nothing was calibrated
    matte.mask[y0:y1, x0:x1] = mask
    matte.valid[y0:y1, x0:x1] = valid_roi
    matte.flow[y0:y1, x0:x1] = np.where((mask & valid_roi)[..., None], flow_roi, 0.0)
    if rho is None and reference is not None:
        rho = np.maximum(lum, 0.0) / np.maximum(reference.signal, 1e-6)
    if rho is not None:
        matte.rho[y0:y1, x0:x1] = np.where(mask, np.clip(rho, 0.0, 1.0), 1.0)
    return matte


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
    man = read_json(man_path)
    for key in ("width", "height", "roi", "code", "packed", "frames", "white"):
        if key not in man:
            raise InputError(man_path, f"manifest lacks '{key}'")
    man["_path"] = str(man_path)
    x0, y0, x1, y1 = man["roi"]
    shape = (y1 - y0, x1 - x0)
    names = [f["file"] for f in man["frames"]] + [man["white"]] + ([man["black"]] if man.get("black") else [])
    return man, {n: read_frame(folder / n, shape) for n in names}, shape


def decode_folder(folder, opts: DecodeOptions = DecodeOptions(), reference=None) -> Matte:
    """Decode a frame folder (manifest.json + frames) into a full-image Matte. `reference`: a folder of the same
    patterns captured without the object (real photos; see docs/FORMATS.md, "Real captures")."""
    folder = Path(folder)
    man, frames, shape = load_frame_folder(folder)
    screen = None
    if reference is not None:
        ref_man, ref_frames, _ = load_frame_folder(reference)
        for key in ("width", "height", "roi"):
            if ref_man[key] != man[key]:
                raise InputError(ref_man["_path"], f"reference {key} {ref_man[key]} differs from {man['_path']}'s "
                                                   f"{man[key]}")
        if CodeSpace.from_dict(ref_man["code"]) != CodeSpace.from_dict(man["code"]):
            raise InputError(ref_man["_path"], f"reference code space differs from {man['_path']}'s")
        screen = fit_screen_map(ref_man, ref_frames, opts)
    mask = read_single(folder / man["mask"], shape) > 0.5 if man.get("mask") else None
    rho = None
    if man.get("rho"):
        rho = read_single(folder / man["rho"], shape)
        if man.get("rho_reference"):
            rho = rho / np.maximum(read_single(folder / man["rho_reference"], shape), 1e-6)
    elif man.get("rho_reference"):  # photos: the white capture over the object-free white capture
        rho = (frames[man["white"]] @ LUMA) / np.maximum(read_single(folder / man["rho_reference"], shape), 1e-6)
    return decode(man, frames, opts, mask=mask, rho=rho, reference=screen)


def write_matte(out, matte: Matte, previews: bool = True) -> list[Path]:
    """flow.exr (R dx, G dy, B valid), rho.exr (Y), mask.exr (Y) and PNG previews."""
    from .flowviz import flow_to_color
    from .io import write_flow_exr, write_gray_exr, write_png

    out = Path(out)
    write_flow_exr(out / "flow.exr", matte.flow, matte.valid)
    write_gray_exr(out / "rho.exr", matte.rho)
    write_gray_exr(out / "mask.exr", matte.mask.astype(np.float32))
    paths = [out / "flow.exr", out / "rho.exr", out / "mask.exr"]
    if previews:
        write_png(out / "flow.png", flow_to_color(matte.flow, matte.valid))
        write_png(out / "rho.png", (np.clip(matte.rho, 0, 1) * 255 + 0.5).astype(np.uint8))
        write_png(out / "mask.png", matte.mask.astype(np.uint8) * 255)
        paths += [out / "flow.png", out / "rho.png", out / "mask.png"]
    return paths


@click.command("decode-graycode")
@click.argument("frames_dir", type=click.Path(file_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Output folder (default: FRAMES_DIR/decoded).")
@click.option("--reference", type=click.Path(file_okay=False), default=None,
              help="Photos: the same patterns captured without the object (same camera and monitor, undistorted). "
                   "Maps screen texels to image pixels, gives the mask and rho (white over the reference's white).")
@click.option("--min-contrast", type=float, default=DecodeOptions.min_contrast, show_default=True,
              help="A bit is trusted when |P - inverse| >= this fraction of (white - black).")
@click.option("--min-signal", type=float, default=DecodeOptions.min_signal, show_default=True,
              help="Pixels whose white - black is below this (unit scale) see no screen: invalid.")
def decode_cmd(frames_dir, out, reference, min_contrast, min_signal):
    """Decode a Gray-code frame folder (manifest.json + EXR/PNG/JPG frames) into flow.exr, rho.exr, mask.exr."""
    import time

    t0 = time.perf_counter()
    matte = decode_folder(frames_dir, DecodeOptions(min_contrast, min_signal), reference=reference)
    dt = time.perf_counter() - t0
    out = Path(out) if out else Path(frames_dir) / "decoded"
    write_matte(out, matte)
    m = matte.mask
    ref = ""
    if matte.screen is not None:
        ref = (f" (screen map from {reference}: rms {matte.screen.rms_px:.2f} px, "
               f"{100 * matte.screen.inlier_fraction:.0f} % inliers)")
    click.echo(f"decoded in {dt:.2f} s{ref}: mask {int(m.sum())} px, valid {int((matte.valid & m).sum())} px "
               f"inside; wrote flow.exr, rho.exr, mask.exr and previews to {out}")
