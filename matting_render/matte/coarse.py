"""Coarse decoding of noisy frames: the Gray bits that survive blur and noise, and the precision they give.

Blur erases the finest bits first (a Gaussian of 1.5 px keeps 6 % of the contrast of the 4-texel-period bit at
1-px texels, half of the 8-texel one's). Reflected Gray code: the bits above a dead one still give the position
to within 2^(dead bits) texels. Per pixel and axis, bits are taken most significant first while each is alive
around the pixel (its 7x7 RMS above the noise); a bit read under the noise (a pixel near that bit's edge) is
left free, both values kept. The candidates form a hull of texels [lo, hi]: a free bit with sure bits below it
(the usual case: the pixel sits on its edge) widens the hull by one cell, not to the whole block. The stated
precision is half the hull plus a margin for a bit read sure but wrong just past its edge (docs/FORMATS.md,
"Precision"). Valid pixels (every bit trusted) keep their full decode; this only adds the others.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Coarse:
    """Per roi pixel and axis ("x", "y"): the hull of candidate texels lo..hi (int64, inclusive); decoded: at
    least the most significant bit of both axes alive and the pixel sees the screen."""

    lo: dict
    hi: dict
    rest: dict   # per axis: the bits below the last one alive (dead: left out of the hull)
    decoded: np.ndarray

    def centre(self, axis: str) -> np.ndarray:
        """Texel index (fractional) of the hull's middle."""
        return (self.lo[axis] + self.hi[axis]) / 2.0

    def half_width(self, axis: str, margin: float) -> np.ndarray:
        """Texels from the hull's middle to beyond its outer edges, plus `margin` texels or half a cell (2^rest
        texels), whichever is more: blur that kills the bits below a cell also widens the band about a bit's edge
        where noise can flip it past the sure threshold."""
        return (self.hi[axis] - self.lo[axis] + 1) / 2.0 + np.maximum(margin, np.ldexp(0.5, self.rest[axis]))


def coarse_codes(order: list, diff: np.ndarray, sure: np.ndarray, alive: np.ndarray, sees: np.ndarray,
                 bits: dict, sizes: dict) -> Coarse:
    """order: (axis, bit) per pair, most significant first (PatternFrames.order); diff: (pairs, h, w) P - inverse;
    sure: the bit's sign can be trusted; alive: the bit is not blurred out around the pixel; sees: the pixel sees
    the screen; bits / sizes: per axis the code's bits and texel count."""
    lo, hi, dead, decoded = {}, {}, {}, sees.copy()
    for axis in ("x", "y"):
        ks = [k for k, (a, _) in enumerate(order) if a == axis]
        a_lo, a_hi = np.zeros(sees.shape, np.int64), np.zeros(sees.shape, np.int64)
        live, used = sees.copy(), np.zeros(sees.shape, np.int64)
        for k in ks:
            live &= alive[k]
            g = (diff[k] > 0).astype(np.int64)
            # binary bit = previous binary bit XOR Gray bit; appending keeps the order of the prefixes, so the
            # hull's ends extend by their own next bit; a free bit: the low end takes 0, the high end 1
            n_lo = np.where(sure[k], 2 * a_lo + ((a_lo & 1) ^ g), 2 * a_lo)
            n_hi = np.where(sure[k], 2 * a_hi + ((a_hi & 1) ^ g), 2 * a_hi + 1)
            np.copyto(a_lo, n_lo, where=live)
            np.copyto(a_hi, n_hi, where=live)
            used += live
        rest = bits[axis] - used
        first, last = a_lo << rest, ((a_hi + 1) << rest) - 1
        decoded &= (used > 0) & (first < sizes[axis])
        lo[axis], hi[axis], dead[axis] = first, np.minimum(last, sizes[axis] - 1), rest
    return Coarse(lo, hi, dead, decoded)


def add_coarse(matte, cs, codes: dict, trusted: np.ndarray, coarse: Coarse | None, mask: np.ndarray, reference,
               roi, margin: float) -> None:
    """matte.coarse_flow, precision, decoded: valid pixels with their full code, the others with the middle of
    their coarse hull (docs/FORMATS.md, "Precision"). Exact frames: half a texel where valid, nothing elsewhere;
    noisy ones add `margin` texels. Outside the mask the flow is 0 at a valid pixel's precision."""
    x0, y0, x1, y1 = roi
    if coarse is None:
        cx, cy, hx, hy, decoded = codes["x"], codes["y"], 0.5, 0.5, trusted
    else:
        cx, cy = (np.where(trusted, codes[a], coarse.centre(a)) for a in ("x", "y"))
        hx, hy = (np.where(trusted, 0.5 + margin, coarse.half_width(a, margin)) for a in ("x", "y"))
        decoded = trusted | coarse.decoded
    if reference is None:
        q = [cs.landing(cx), cs.landing(cy)]
        prec = [np.broadcast_to(np.divide(hx, cs.subpixel), cx.shape), np.broadcast_to(np.divide(hy, cs.subpixel),
                                                                                      cy.shape)]
        full = np.float64(0.5 + (margin if coarse is not None else 0.0)) / cs.subpixel
        full = [np.full(cx.shape, full), np.full(cx.shape, full)]
    else:   # a homography maps the hull's box to a quadrilateral: its corners bound it
        q = list(reference.to_image(cx, cy))
        corners = [reference.to_image(cx + sx * hx, cy + sy * hy) for sx in (-1, 1) for sy in (-1, 1)]
        prec = [np.max([np.abs(c[i] - q[i]) for c in corners], axis=0) for i in range(2)]
        full = prec   # outside the mask the reference's own decode is the screen: as precise as the pixel's code
    flow = [q[0] - np.arange(x0, x1), q[1] - np.arange(y0, y1)[:, None]]
    H, W = matte.valid.shape
    matte.coarse_flow, matte.precision = np.zeros((H, W, 2), np.float32), np.zeros((H, W, 2), np.float32)
    matte.decoded = np.zeros((H, W), bool)
    inside = mask & decoded
    matte.decoded[y0:y1, x0:x1] = inside | ~mask
    if reference is not None:
        matte.decoded[y0:y1, x0:x1] &= reference.trusted
    for c in range(2):
        matte.coarse_flow[y0:y1, x0:x1, c] = np.where(inside, flow[c], 0.0)
        matte.precision[y0:y1, x0:x1, c] = np.where(inside, prec[c], np.where(mask, 0.0, full[c]))
    matte.precision[~matte.decoded] = 0.0
