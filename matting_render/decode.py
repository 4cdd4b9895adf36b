"""Decode Gray-code calibration frames into the matte: refractive flow, validity, attenuation rho, mask.

Per pixel and bit: bit = P > inverse(P), trusted only where |P - inverse(P)| is both a large enough fraction of
(white - black) (OpenCV structured-light practice) and several times the pixel's noise (estimated from the frames
themselves, or from the spread of repeated captures) in a neighbourhood where that bit is not blurred out. A pixel
is valid when every bit of both axes is trusted, the code lies inside the code space, the pixel is not lit only
through the blur of a brighter neighbour, and, where noise could have flipped a bit, its neighbours predict its
code; total internal reflection and rays that miss the screen leave white ~ black and so come out invalid rather
than guessed. Noise-free frames (renders) have a noise estimate of exactly 0: the contrast test alone decides.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from .errors import InputError
from .graycode import CodeSpace, gray_decode
from .io import read_exr, read_image, read_json, to_unit_float
from .manifest import check_manifest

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
    # noise (sigma of P - inverse(P), per bit and pixel: bit_noise); the k values are measured in
    # docs/RENDERING.md, "Decoding under camera noise"
    noise_k: float = 1.5        # |P - inverse(P)| must also reach this many sigmas
    live_k: float = 2.0         # and the bit's 7x7 RMS of P - inverse(P) this many (a blurred-out bit: about 1)
    signal_k: float = 4.0       # white - black must reach this many sigmas
    min_fill: float = 0.5       # white - black under this fraction of the brightest within 2 px: lit by blur only
    sure_k: float = 6.0         # a pixel with a bit under this many sigmas must fit its neighbours (consistent)
    max_jump: float = 2.0       # px per axis by which the neighbours' prediction may miss


def bits_to_int(bits: np.ndarray) -> np.ndarray:
    """(bits, h, w) booleans, most significant first -> integers."""
    weights = (1 << np.arange(bits.shape[0] - 1, -1, -1, dtype=np.int64))[:, None, None]
    return (bits.astype(np.int64) * weights).sum(axis=0)


def decode_codes(pos: np.ndarray, neg: np.ndarray, signal: np.ndarray, min_contrast: float,
                 noise_floor: np.ndarray | float = 0.0, live: np.ndarray | bool = True):
    """Gray bits of one axis -> (binary code, trusted). pos/neg/signal: (bits, h, w), most significant first;
    noise_floor: (bits, h, w) the least |pos - neg| that noise cannot fake; live: (bits, h, w) where the bit's
    pattern stands out of the noise around the pixel at all."""
    diff = pos - neg
    trusted = ((np.abs(diff) >= np.maximum(min_contrast * signal, noise_floor)) & live).all(axis=0)
    return gray_decode(bits_to_int(diff > 0)), trusted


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


def captured(man: dict, frames: dict[str, np.ndarray], entry, what: str) -> np.ndarray:
    """Every capture of one frame entry, stacked: (captures, h, w, 3) (a view when there is one)."""
    names = capture_files(man, entry, what)
    return frames[names[0]][None] if len(names) == 1 else np.stack([frames[n] for n in names])


def box_mean(planes: np.ndarray, size: int) -> np.ndarray:
    """Mean of each (h, w) plane over size x size pixels (of non-negative planes: never below 0)."""
    import cv2

    # cv2's running sums leave -1e-9 where a plane is all zeros: clamp, so that sqrt never gives NaN
    return np.maximum(np.stack([cv2.blur(p, (size, size), borderType=cv2.BORDER_REFLECT) for p in planes]), 0.0)


def bit_noise(pos: np.ndarray, neg: np.ndarray, base: np.ndarray, spread: np.ndarray | None = None,
              size: int = 7) -> np.ndarray:
    """Noise sigma of pos - neg per bit and pixel, (pairs, h, w) float32. pos/neg/base (white + black): (pairs, h, w).

    Blur is linear, so pos + neg - base is the same for every pair of a pixel; about its median (which absorbs the
    white/black noise all pairs share) it is pure noise, of the same variance as pos - neg. Taken per bit over
    size x size pixels: clipping at black and white leaves a half-lit (blurred-out) bit up to 1.7 times noisier than
    a black/white one. But at most twice the pixel's median over the bits: a camera's gamma curve adds to half-lit
    bits a residual that is not noise. `spread`: (pairs, h, w) variance of pos + neg between repeated captures,
    used instead."""
    if spread is None:
        r = pos + neg - base
        if not r.any():   # exact frames (renders): no noise, and no median over every pixel to find that out
            return np.zeros_like(r)
        spread = np.square(r - np.median(r, axis=0))
    sigma = np.sqrt(box_mean(spread.astype(np.float32), size))
    return np.minimum(sigma, 2 * np.median(sigma, axis=0))


def lit_directly(lum: np.ndarray, min_fill: float) -> np.ndarray:
    """Pixels whose white - black reaches min_fill of the brightest 3x3 mean (against noise) within 2 px. Past a
    screen edge or a totally reflecting boundary, blur lends a dark pixel its lit neighbour's code, a pixel or more
    away; an attenuating object dims a whole region, not one pixel against its neighbours."""
    import cv2

    smooth = cv2.blur(lum.astype(np.float32), (3, 3), borderType=cv2.BORDER_REFLECT)
    return lum >= min_fill * cv2.dilate(smooth, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REFLECT)


def consistent(codes: dict, trusted: np.ndarray, shaky: np.ndarray, subpixel: int, max_jump: float) -> np.ndarray:
    """Trusted pixels, less the `shaky` ones (a bit read close to the noise) whose code no trusted neighbours
    predict to within max_jump px per axis: a misread bit throws a pixel's code far from its neighbours'. Any of:
    a 4-neighbour's code (flat flow), the line through p+e and p+2e (one side is enough at a silhouette, where the
    flow jumps legitimately), the midpoint of p-e and p+e. Linear predictions let steep smooth flow pass: behind a
    glass sphere the view is inverted, and the nearest-neighbour rule alone would drop most of it. Bits read far
    above the noise (every bit of a clean render) are not second-guessed: their flow may jump anywhere."""
    h, w = trusted.shape
    tol2 = 2 * max_jump * subpixel   # texels, doubled: predictions are compared at twice their value (integers)
    pad = [np.pad(a, 2) for a in (codes["x"], codes["y"], trusted)]

    def at(arr, dy, dx):
        return arr[2 + dy:2 + dy + h, 2 + dx:2 + dx + w]

    def agrees(pred2_x, pred2_y, ok):
        return ok & (np.abs(2 * codes["x"] - pred2_x) <= tol2) & (np.abs(2 * codes["y"] - pred2_y) <= tol2)

    keep = np.zeros((h, w), bool)
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        (x1, y1, t1), (x2, y2, t2) = ([at(a, k * dy, k * dx) for a in pad] for k in (1, 2))
        keep |= agrees(2 * (x1 - dx * subpixel), 2 * (y1 - dy * subpixel), t1)
        keep |= agrees(2 * (2 * x1 - x2), 2 * (2 * y1 - y2), t1 & t2)
        if dy + dx > 0:   # p-e and p+e, once per axis
            x0, y0, t0 = (at(a, -dy, -dx) for a in pad)
            keep |= agrees(x0 + x1, y0 + y1, t0 & t1)
    return trusted & (keep | ~shaky)


def read_codes(man: dict, frames: dict[str, np.ndarray], opts: DecodeOptions = DecodeOptions()):
    """Frames -> (code space, {"x", "y"}: texel index per roi pixel, trusted: every bit of both axes readable above
    noise and a neighbour agrees, white - black luminance per roi pixel)."""
    where = man.get("_path", "manifest.json")
    cs = CodeSpace.from_dict(man["code"])
    if cs.kind != "gray":
        raise InputError(where, f"decoder expects Gray codes, manifest says {cs.kind}")
    white = captured(man, frames, man["white"], "white").mean(axis=0)
    black = captured(man, frames, man["black"], "black").mean(axis=0) if man.get("black") else np.zeros_like(white)

    def level(img, ch):  # packed: each pattern has its own channel (and white/black level); else luminance
        return img[..., ch] if man["packed"] else img @ LUMA

    wb = [(level(white, c), level(black, c)) for c in (range(3) if man["packed"] else [0])]   # per channel
    value, spread, chan, signal_chan = {}, {}, {}, {}
    for i, fr in enumerate(man["frames"]):
        stack = captured(man, frames, fr["file"], f"frames[{i}].file")
        for ch, (axis, bit, inv) in enumerate(fr["patterns"]):
            key, lv = (axis, int(bit), int(inv)), level(stack, ch)
            value[key] = lv[0] if len(lv) == 1 else lv.mean(axis=0)
            if len(lv) > 1:
                spread[key] = lv.var(axis=0, ddof=1) / len(lv)   # variance of the mean
            chan[key] = signal_chan[(axis, int(bit))] = ch if man["packed"] else 0   # signal: the later of a pair
    order = [(axis, b) for axis, bits in (("x", cs.bits_x), ("y", cs.bits_y)) for b in reversed(range(bits))]
    missing = [(axis, b, inv) for axis, b in order for inv in (0, 1) if (axis, b, inv) not in value]
    if missing:
        raise InputError(where, f"no frame holds pattern {missing[0]}")

    def pairs(d, inv):
        return np.stack([d[(axis, b, inv)] for axis, b in order])

    pos, neg = pairs(value, 0), pairs(value, 1)
    var = pairs(spread, 0) + pairs(spread, 1) if len(spread) == len(value) else None   # every frame repeated
    base = np.stack([sum(wb[chan[(axis, b, 0)]]) + sum(wb[chan[(axis, b, 1)]]) for axis, b in order]) / 2
    sigma = bit_noise(pos, neg, base, var)
    noisy = bool(sigma.any())   # renders: exactly 0, and the contrast test alone decides
    diff = pos - neg
    live = np.sqrt(box_mean(np.square(diff), 7)) >= opts.live_k * sigma if noisy else True   # not blurred out
    lum = (white - black) @ LUMA
    trusted = lum >= np.maximum(opts.min_signal, opts.signal_k * np.median(sigma, axis=0) if noisy else 0.0)
    trusted &= lit_directly(lum, opts.min_fill)
    signal = np.stack([np.maximum(np.subtract(*wb[signal_chan[(axis, b)]]), 0.0) for axis, b in order])
    codes, i = {}, 0
    for axis, bits, n in (("x", cs.bits_x, cs.cols), ("y", cs.bits_y, cs.rows)):
        axis_live = live[i:i + bits] if noisy else True
        codes[axis], ok = decode_codes(pos[i:i + bits], neg[i:i + bits], signal[i:i + bits], opts.min_contrast,
                                       opts.noise_k * sigma[i:i + bits], axis_live)
        trusted &= ok & (codes[axis] < n)
        i += bits
    if noisy:
        shaky = (np.abs(diff) < opts.sure_k * sigma).any(axis=0)   # noise could have flipped a bit
        trusted = consistent(codes, trusted, shaky, cs.subpixel, opts.max_jump)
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
        white = captured(man, frames, man["white"], "white").mean(axis=0)
        rho = (white @ LUMA) / np.maximum(read_single(folder / man["rho_reference"], shape), 1e-6)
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
