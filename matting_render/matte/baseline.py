"""The published recipe's decoder, kept only to compare against (bench and tests).

Plain binary codes, no inverse patterns; each frame is divided by its own maximum and thresholded at 190/255;
integer landing points; no validity beyond the object mask.
"""
from __future__ import annotations

import numpy as np

from .decode import bits_to_int
from .files import Matte
from .frames import LUMA
from .graycode import CodeSpace

PUBLISHED_THRESHOLD = 190 / 255


def decode_fixed_threshold(man: dict, frames: dict[str, np.ndarray], mask: np.ndarray,
                           threshold: float = PUBLISHED_THRESHOLD) -> Matte:
    cs = CodeSpace.from_dict(man["code"])
    W, H = int(man["width"]), int(man["height"])
    x0, y0, x1, y1 = man["roi"]
    bit_img = {}
    for fr in man["frames"]:
        img = frames[fr["file"]] @ LUMA
        for axis, bit, _inverse in fr["patterns"]:
            bit_img[(axis, int(bit))] = (img / max(float(img.max()), 1e-12)) > threshold
    codes = {}
    for axis, bits in (("x", cs.bits_x), ("y", cs.bits_y)):
        b = np.stack([bit_img[(axis, k)] for k in reversed(range(bits))])
        codes[axis] = bits_to_int(b)
        if cs.kind == "gray":
            from .graycode import gray_decode
            codes[axis] = gray_decode(codes[axis])
    v, u = np.mgrid[y0:y1, x0:x1]
    flow = np.stack([cs.landing(codes["x"]) - u, cs.landing(codes["y"]) - v], -1).astype(np.float32)
    matte = Matte.empty(W, H)
    matte.mask[y0:y1, x0:x1] = mask
    matte.flow[y0:y1, x0:x1] = np.where(mask[..., None], flow, 0)
    return matte
