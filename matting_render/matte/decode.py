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

import numpy as np

from ..errors import InputError
from .coarse import add_coarse, coarse_codes
from .files import Matte
from .frames import LUMA, capture_files, load_frame_folder, read_single
from .graycode import CodeSpace
from .median import median0, median_network  # noqa: F401  (median_network: tests reach it here)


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
    # coarse decoding (matte/coarse.py): a bit is sure under max(min_contrast (w - b), coarse_k sigma), and the
    # stated precision adds coarse_margin texels for a sure bit misread just past its edge
    coarse_k: float = 1.5
    coarse_margin: float = 1.0
    coarse_fill: float = 0.75
    coarse_live_k: float = 3.0


def bits_to_int(bits: np.ndarray) -> np.ndarray:
    """(bits, h, w) booleans, most significant first -> integers."""
    weights = (1 << np.arange(bits.shape[0] - 1, -1, -1, dtype=np.int64))[:, None, None]
    return (bits.astype(np.int64) * weights).sum(axis=0)


def captured(man: dict, frames: dict[str, np.ndarray], entry, what: str) -> np.ndarray:
    """Every capture of one frame entry, stacked: (captures, h, w, 3) (a view when there is one)."""
    names = capture_files(man, entry, what)
    return frames[names[0]][None] if len(names) == 1 else np.stack([frames[n] for n in names])


def box_mean(planes: np.ndarray, size: int) -> np.ndarray:
    """Mean of each (h, w) plane over size x size pixels (of non-negative planes: never below 0)."""
    import cv2

    out = np.empty_like(planes)   # cv2 writes into dst only when it has the right type
    for p, o in zip(planes, out):
        cv2.blur(p, (size, size), dst=o, borderType=cv2.BORDER_REFLECT)
    # cv2's running sums leave -1e-9 where a plane is all zeros: clamp, so that sqrt never gives NaN
    return np.maximum(out, 0.0, out=out)


def bit_noise(pos: np.ndarray, neg: np.ndarray, base: np.ndarray, spread: np.ndarray | None = None,
              size: int = 7) -> np.ndarray:
    """Noise sigma of pos - neg per bit and pixel, (pairs, h, w) float32. pos/neg/base (white + black): (pairs, h, w).

    Blur is linear, so pos + neg - base is the same for every pair of a pixel; about its median (which absorbs the
    white/black noise all pairs share) it is pure noise, of the same variance as pos - neg. Taken per bit over
    size x size pixels: clipping at black and white leaves a half-lit (blurred-out) bit up to 1.7 times noisier than
    a black/white one. But at most twice the pixel's median over the bits: a camera's gamma curve adds to half-lit
    bits a residual that is not noise. `spread`: (pairs, h, w) variance of pos + neg between repeated captures,
    used instead."""
    return residual_noise(pos + neg - base if spread is None else None, spread, size)


def residual_noise(resid: np.ndarray | None, spread: np.ndarray | None = None, size: int = 7) -> np.ndarray:
    """bit_noise from the residuals pos + neg - base, (pairs, h, w), or from `spread` (then resid is unused).
    Overwrites resid."""
    if spread is None:
        if not resid.any():   # exact frames (renders): no noise, and no median over every pixel to find that out
            return np.zeros_like(resid)
        spread = np.square(np.subtract(resid, median0(resid), out=resid), out=resid)
    sigma = np.sqrt(box_mean(spread.astype(np.float32, copy=False), size))
    return np.minimum(sigma, 2 * median0(sigma), out=sigma)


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


class PatternFrames:
    """A manifest's frames, read by image rows: each pattern's level (luminance, or its channel when packed,
    averaged over captures) and white and black are computed when a block of rows is read, and never kept."""

    def __init__(self, man: dict, frames: dict[str, np.ndarray]):
        where = man.get("_path", "manifest.json")
        self.frames, self.packed, self.cs = frames, man["packed"], CodeSpace.from_dict(man["code"])
        if self.cs.kind != "gray":
            raise InputError(where, f"decoder expects Gray codes, manifest says {self.cs.kind}")
        self.white = capture_files(man, man["white"], "white")
        self.black = capture_files(man, man["black"], "black") if man.get("black") else None
        self.at, chan, signal_chan, self.repeated = {}, {}, {}, True   # repeated: every frame has several captures
        for i, fr in enumerate(man["frames"]):
            names = capture_files(man, fr["file"], f"frames[{i}].file")
            self.repeated &= len(names) > 1
            for ch, (axis, bit, inv) in enumerate(fr["patterns"]):
                self.at[(axis, int(bit), int(inv))] = names, ch
                chan[(axis, int(bit), int(inv))] = signal_chan[(axis, int(bit))] = ch if self.packed else 0
        cs = self.cs
        self.order = [(axis, b) for axis, bits in (("x", cs.bits_x), ("y", cs.bits_y)) for b in reversed(range(bits))]
        missing = [(axis, b, inv) for axis, b in self.order for inv in (0, 1) if (axis, b, inv) not in chan]
        if missing:
            raise InputError(where, f"no frame holds pattern {missing[0]}")
        # per pair: the channels of its white/black level (P's, inverse's) and of its signal (the later of the two)
        self.pair_chans = [(chan[(axis, b, 0)], chan[(axis, b, 1)]) for axis, b in self.order]
        self.sig = [signal_chan[key] for key in self.order]
        self.shape = frames[self.white[0]].shape[:2]
        self.recent = {}   # packed: the last two frames read (a pair spans two at most), split into channels

    def stack(self, names: list[str], rows: slice) -> np.ndarray:
        """The captures of one entry over image rows `rows`, (captures, rows, w, 3) (a view for one capture)."""
        return self.frames[names[0]][None, rows] if len(names) == 1 else np.stack([self.frames[n][rows] for n in names])

    def white_black(self, rows: slice):
        """(white, black) over `rows`, each with its level per channel (luminance unpacked)."""
        white = self.stack(self.white, rows).mean(axis=0)   # pixel by pixel as the whole frames' mean
        black = self.stack(self.black, rows).mean(axis=0) if self.black else np.zeros_like(white)
        chans = range(3) if self.packed else [0]
        levels = [(np.ascontiguousarray(white[..., c]), np.ascontiguousarray(black[..., c])) if self.packed
                  else (white @ LUMA, black @ LUMA) for c in chans]
        return white, black, levels

    def level(self, key, rows: slice):
        """(the level of pattern (axis, bit, inverse) over `rows`, the variance of that mean or None: one capture)."""
        names, ch = self.at[key]
        if self.packed and len(names) == 1:   # each frame read from memory once, not once per channel
            tag = (names[0], rows.start, rows.stop)
            if tag not in self.recent:
                import cv2

                block = self.frames[names[0]][rows]
                self.recent[tag] = [cv2.extractChannel(block, c) if block.flags.c_contiguous   # a little faster
                                    else np.ascontiguousarray(block[..., c]) for c in range(block.shape[-1])]
                if len(self.recent) > 2:
                    del self.recent[next(iter(self.recent))]
            return self.recent[tag][ch], None
        # a row block's level is bit for bit that rows of the whole frame's (numpy's matmul goes row by row)
        stack = self.stack(names, rows)
        lv = stack[..., ch] if self.packed else stack @ LUMA
        return (lv[0], None) if len(lv) == 1 else (lv.mean(axis=0), lv.var(axis=0, ddof=1) / len(lv))


@dataclass
class Noise:
    """Kept for noisy frames, per pair (most significant first): P - inverse(P) and the residual
    P + inverse(P) - base, or (repeated captures: is_spread) the variance of P + inverse(P)."""

    diff: np.ndarray
    resid: np.ndarray
    is_spread: bool


BLOCK_PIXELS = 1 << 15   # per row block of an exact decode: its working planes stay in the CPU cache


def gray_pass(pf: PatternFrames, base: list, rows: slice, noise: Noise | None = None):
    """One pass over the pattern pairs (most significant bit first) in image rows `rows`, each frame read once ->
    ({"x", "y"}: int32 texel index, {signal channel: the least |P - inverse(P)| over its bits}). The binary code is
    the running XOR of the Gray bits, gathered 8 bits to a uint8 plane. Without `noise`: None at the first residual
    P + inverse(P) - base not exactly 0 (renders: never; `base` free of inf); with it, every pair's difference and
    residual (variance of repeated captures) is kept there."""
    planes, least = {}, {}
    for k, (axis, b) in enumerate(pf.order):
        (p, var_p), (n, var_n) = pf.level((axis, b, 0), rows), pf.level((axis, b, 1), rows)
        if not k:
            tmp, gray = np.empty(p.shape, np.result_type(p, n)), np.empty(p.shape, bool)
        if noise is None:
            if np.not_equal(np.add(p, n, out=tmp), base[k], out=gray).any():   # base finite: residual != 0
                return None
            diff = np.subtract(p, n, out=tmp)
        else:
            if noise.is_spread:
                np.add(var_p, var_n, out=noise.resid[k])
            else:
                np.subtract(np.add(p, n, out=noise.resid[k]), base[k], out=noise.resid[k])
            diff = np.subtract(p, n, out=noise.diff[k])
        if not k or pf.order[k - 1][0] != axis:
            run = np.zeros(p.shape, np.uint8)   # the binary bit: Gray bits XORed from the most significant down
        np.bitwise_xor(run, np.greater(diff, 0, out=gray).view(np.uint8), out=run)
        mag = np.abs(diff, out=tmp)
        if (axis, b // 8) in planes:
            acc = planes[(axis, b // 8)]
            acc += acc
            acc += run
        else:
            planes[(axis, b // 8)] = run.copy()
        if pf.sig[k] in least:
            np.minimum(least[pf.sig[k]], mag, out=least[pf.sig[k]])
        else:
            least[pf.sig[k]] = mag.copy()
    codes = {}
    for (axis, _), plane in sorted(planes.items(), reverse=True):   # most significant 8 bits first
        codes[axis] = plane.astype(np.int32) if axis not in codes else np.bitwise_or(codes[axis] << 8, plane)
    return codes, least


def decode_rows(pf: PatternFrames, rows: slice, opts: DecodeOptions, out: dict, noise: Noise | None = None) -> bool:
    """Image rows `rows` into `out`: "lum" (white - black luminance), "x", "y" (texel index) and "trusted" as far as
    no neighbours and no noise estimate are needed: white - black >= min_signal, every bit |P - inverse(P)| >=
    min_contrast (white - black) of its channel, the code inside the code space. Without `noise`: False (and
    nothing trustworthy written) where a residual is not exactly 0 or white + black has an inf; see gray_pass."""
    white, black, wb = pf.white_black(rows)
    bases = {cc: (sum(wb[cc[0]]) + sum(wb[cc[1]])) / 2 for cc in set(pf.pair_chans)}   # one plane unpacked
    if noise is None and any(np.isinf(base).any() for base in bases.values()):
        return False
    found = gray_pass(pf, [bases[cc] for cc in pf.pair_chans], rows, noise)
    if found is None:
        return False
    codes, least = found
    lum = (white - black) @ LUMA
    trusted = lum >= np.maximum(opts.min_signal, 0.0)
    for c, mag in least.items():   # the least over the bits: every bit |P - inverse(P)| >= min_contrast (w - b)
        trusted &= mag >= opts.min_contrast * np.maximum(np.subtract(*wb[c]), 0.0)
    trusted &= (codes["x"] < pf.cs.cols) & (codes["y"] < pf.cs.rows)
    for key, a in (("lum", lum), ("trusted", trusted), ("x", codes["x"]), ("y", codes["y"])):
        if key not in out:
            out[key] = np.empty(pf.shape, a.dtype)
        out[key][rows] = a
    return True


def noise_tests(noise: Noise, lum: np.ndarray, spans: list, order: list, opts: DecodeOptions):
    """Noisy frames: (trusted: white - black well above the noise, every bit several sigma out of it and its
    pattern alive around the pixel; shaky: some bit under sure_k sigma; sees: white - black well above the noise;
    per pair sure: the bit over min_contrast of its white - black (`spans`) and coarse_k sigma, alive: not blurred
    out), or None when the estimate is 0 anyway."""
    sigma = residual_noise(None, noise.resid) if noise.is_spread else residual_noise(noise.resid)
    if not sigma.any():
        return None
    sees = lum >= np.maximum(opts.min_signal, opts.signal_k * median0(sigma))
    ok, shaky = sees.copy(), np.zeros_like(sees)
    sure, alive = np.empty(noise.diff.shape, bool), np.empty(noise.diff.shape, bool)
    amp = None
    for k, (d, s) in enumerate(zip(noise.diff, sigma)):
        mag = np.abs(d)
        ok &= mag >= opts.noise_k * s
        ms = box_mean(np.square(d)[None], 7)[0]
        rms = np.sqrt(ms)
        ok &= rms >= opts.live_k * s   # not blurred out
        np.greater_equal(rms, opts.coarse_live_k * s, out=alive[k])
        if k and order[k - 1][0] == order[k][0]:
            # blur takes a bit's contrast to about the square of the next coarser one's (a Gaussian: the 4th
            # power): a finer bit much stronger than that is a bias (aliasing, moire), not its pattern
            alive[k] &= np.square(amp) * spans[k] >= opts.coarse_live_k * np.sqrt(2) * s
        # the bit's contrast (first harmonic, noise taken out) as a fraction of white - black, for the next
        amp = np.minimum(np.sqrt(2 * np.maximum(ms - np.square(s), 0)) / np.maximum(spans[k], 1e-12), 1.0)
        shaky |= mag < opts.sure_k * s   # noise could have flipped it
        np.greater_equal(mag, np.maximum(opts.min_contrast * spans[k], opts.coarse_k * s), out=sure[k])
    return ok, shaky, sees, sure, alive


def read_codes(man: dict, frames: dict[str, np.ndarray], opts: DecodeOptions = DecodeOptions()):
    """Frames -> (code space, {"x", "y"}: texel index per roi pixel, trusted: every bit of both axes readable above
    noise and a neighbour agrees, white - black luminance per roi pixel)."""
    return read_all(man, frames, opts)[:4]


def read_all(man: dict, frames: dict[str, np.ndarray], opts: DecodeOptions = DecodeOptions()):
    """read_codes' four and the coarse decode of noisy frames (coarse.Coarse; None for exact frames: every pixel
    is valid or nothing). Exact frames (renders) are decoded in row blocks that stay in the CPU cache, each frame
    read once; noisy ones (photos) whole, keeping what the noise estimate needs."""
    pf, out, noise = PatternFrames(man, frames), {}, None
    step = max(1, BLOCK_PIXELS // pf.shape[1])
    if pf.repeated or not all(decode_rows(pf, slice(y, y + step), opts, out) for y in range(0, pf.shape[0], step)):
        dtype = pf.level((*pf.order[0], 0), slice(0, 1))[0].dtype   # of the levels (float32 frames: float32)
        noise = Noise(*np.empty((2, len(pf.order)) + pf.shape, dtype), pf.repeated)
        decode_rows(pf, slice(None), opts, out, noise)
    codes, trusted, lum = {"x": out["x"], "y": out["y"]}, out["trusted"], out["lum"]
    trusted &= lit_directly(lum, opts.min_fill)
    tests, coarse = None, None
    if noise is not None:
        wb = pf.white_black(slice(None))[2]
        spans = [np.maximum(np.subtract(*wb[c]), 0.0) for c in pf.sig]
        tests = noise_tests(noise, lum, spans, pf.order, opts)
    if tests is not None:
        ok, shaky, sees, sure, alive = tests
        trusted &= ok
        trusted = consistent(codes, trusted, shaky, pf.cs.subpixel, opts.max_jump)
        cs, sees = pf.cs, sees & lit_directly(lum, opts.coarse_fill)
        coarse = coarse_codes(pf.order, noise.diff, sure, alive, sees, {"x": cs.bits_x, "y": cs.bits_y},
                              {"x": cs.cols, "y": cs.rows})
    return pf.cs, codes, trusted, lum, coarse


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
    _, codes, trusted, lum, coarse = read_all(man, frames, opts)
    x0, y0, x1, y1 = man["roi"]
    v, u = np.mgrid[y0:y1, x0:x1]
    src_x, src_y, half, points = codes["x"], codes["y"], 0.5, trusted   # half: quantisation, +- texels per axis
    if np.count_nonzero(trusted) < 100 and coarse is not None:
        # blurred past its finest bits: fitted to the middles of hulls of 2 texels (+- 1); the screen is seen
        # wherever the coarse decode reads it
        one = coarse.decoded & (coarse.hi["x"] - coarse.lo["x"] <= 1) & (coarse.hi["y"] - coarse.lo["y"] <= 1)
        if np.count_nonzero(one) >= 100:
            src_x, src_y, half, points, trusted = coarse.centre("x"), coarse.centre("y"), 1.0, one, coarse.decoded
    idx = np.flatnonzero(points)
    if len(idx) < 100:
        raise InputError(where, f"reference: only {len(idx)} pixels see a readable screen (need 100)")
    idx = idx[:: max(1, len(idx) // 200_000)]
    src = np.stack([src_x.ravel()[idx], src_y.ravel()[idx]], -1).astype(np.float64)
    dst = np.stack([u.ravel()[idx], v.ravel()[idx]], -1).astype(np.float64)

    def fit_error(H):
        """(pixels per texel, residual per point, inliers: within a quantisation diagonal plus a pixel)."""
        scale = float(np.sqrt(abs(np.linalg.det(H[:2, :2] / H[2, 2]))))
        qx, qy = apply_homography(H, src[:, 0], src[:, 1])
        resid = np.hypot(qx - dst[:, 0], qy - dst[:, 1])
        return scale, resid, resid < 1.0 + 1.5 * half * scale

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
    # Integer texels alone leave 0.41 texel rms (uniform +-0.5 per axis; +-1: 0.82); allow half a pixel more.
    if inlier_fraction < 0.9 or rms > 0.5 + 0.41 * 2 * half * scale:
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
    cs, codes, trusted, lum, coarse = read_all(man, frames, opts)
    W, H = int(man["width"]), int(man["height"])
    x0, y0, x1, y1 = man["roi"]
    if reference is None:   # per texel index once, then looked up
        qx, qy = (cs.landing(np.arange(1 << bits))[codes[axis]] for axis, bits in (("x", cs.bits_x), ("y", cs.bits_y)))
    else:
        qx, qy = reference.to_image(codes["x"], codes["y"])
    flow_roi = [np.subtract(q, t, out=np.empty(q.shape, np.float32), casting="same_kind")   # float64, then rounded
                for q, t in ((qx, np.arange(x0, x1)), (qy, np.arange(y0, y1)[:, None]))]

    # Without a silhouette frame (photos), the object is where the code moved or could not be read.
    if mask is None:
        if reference is None:
            mask = ~trusted | (np.abs(flow_roi[0]) > 0.5 / cs.subpixel) | (np.abs(flow_roi[1]) > 0.5 / cs.subpixel)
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
    inside = mask & valid_roi
    for c, f in enumerate(flow_roi):   # 0 elsewhere (Matte.empty)
        np.copyto(matte.flow[y0:y1, x0:x1, c], f, where=inside)
    add_coarse(matte, cs, codes, trusted, coarse, mask, reference, man["roi"], opts.coarse_margin)
    if rho is None and reference is not None:
        rho = np.maximum(lum, 0.0) / np.maximum(reference.signal, 1e-6)
    if rho is not None:
        matte.rho[y0:y1, x0:x1] = np.where(mask, np.clip(rho, 0.0, 1.0), 1.0)
    return matte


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
