"""Reflected binary Gray-code patterns over a code space that covers the screen (docs/FORMATS.md, "Code space").

The same patterns serve renders (a code space finer than the pixel grid, with a margin beyond the frame) and real
captures (`matting-render patterns` writes them as 16-bit PNGs with a manifest, to show on a monitor).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

Pattern = tuple[str, int, int]  # (axis "x" | "y", bit (0 = least significant), inverse 0 | 1)


@dataclass(frozen=True)
class CodeSpace:
    """Screen texels laid out in image pixels: texel c of an axis is centred at -margin + c / subpixel."""

    width: int
    height: int
    subpixel: int = 1
    margin: int = 0
    kind: str = "gray"   # "gray" (reflected binary) or "binary" (plain; the published recipe, for comparison)

    def __post_init__(self):
        if self.width < 1 or self.height < 1 or self.subpixel < 1 or self.margin < 0:
            raise ValueError(f"invalid code space {self}")
        if self.kind not in ("gray", "binary"):
            raise ValueError(f"unknown code kind {self.kind!r}")

    @property
    def cols(self) -> int:
        return (self.width + 2 * self.margin) * self.subpixel

    @property
    def rows(self) -> int:
        return (self.height + 2 * self.margin) * self.subpixel

    @property
    def bits_x(self) -> int:
        return max(1, math.ceil(math.log2(self.cols)))

    @property
    def bits_y(self) -> int:
        return max(1, math.ceil(math.log2(self.rows)))

    def extent(self, axis: str) -> tuple[float, float]:
        """Image-pixel coordinates of the outer edges of the first and last texel of an axis."""
        n = self.cols if axis == "x" else self.rows
        h = 0.5 / self.subpixel
        return -self.margin - h, -self.margin + (n - 1) / self.subpixel + h

    def landing(self, code: np.ndarray) -> np.ndarray:
        """Texel index -> image-pixel coordinate of the texel centre."""
        return -self.margin + np.asarray(code, np.float64) / self.subpixel

    def to_dict(self) -> dict:
        return dict(asdict(self), cols=self.cols, rows=self.rows, bits_x=self.bits_x, bits_y=self.bits_y)

    @classmethod
    def from_dict(cls, d: dict) -> CodeSpace:
        return cls(int(d["width"]), int(d["height"]), int(d.get("subpixel", 1)), int(d.get("margin", 0)),
                   d.get("kind", "gray"))


def gray_encode(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, np.int64)
    return n ^ (n >> 1)


def gray_decode(g: np.ndarray) -> np.ndarray:
    """Inverse of gray_encode (prefix XOR), vectorised."""
    b = np.asarray(g, np.int64).copy()
    shift = 1
    while shift < 64:
        b ^= b >> shift
        shift <<= 1
    return b


def patterns(cs: CodeSpace, inverse: bool = True) -> list[Pattern]:
    """All patterns, most significant bit first, x then y; each followed by its inverse."""
    out: list[Pattern] = []
    for axis, bits in (("x", cs.bits_x), ("y", cs.bits_y)):
        for bit in reversed(range(bits)):
            out.append((axis, bit, 0))
            if inverse:
                out.append((axis, bit, 1))
    return out


def frame_plan(cs: CodeSpace, packed: bool, inverse: bool = True) -> list[list[Pattern]]:
    """Patterns grouped into frames: three per frame (R, G, B) when packed, else one (shown in all channels)."""
    pats = patterns(cs, inverse)
    step = 3 if packed else 1
    return [pats[i:i + step] for i in range(0, len(pats), step)]


def pattern_1d(cs: CodeSpace, pattern: Pattern) -> np.ndarray:
    """Values (0/1, uint8) of one pattern along its axis: one per texel column (x) or row (y)."""
    axis, bit, inv = pattern
    n = cs.cols if axis == "x" else cs.rows
    codes = np.arange(n) if cs.kind == "binary" else gray_encode(np.arange(n))
    v = ((codes >> bit) & 1).astype(np.uint8)
    return 1 - v if inv else v


def frame_image(cs: CodeSpace, frame: list[Pattern], packed: bool) -> np.ndarray:
    """A whole frame over the code space, rows x cols x 3, values 0/1 (float32)."""
    img = np.zeros((cs.rows, cs.cols, 3), np.float32)
    for ch, pat in enumerate(frame):
        v = pattern_1d(cs, pat).astype(np.float32)
        plane = np.broadcast_to(v[None, :] if pat[0] == "x" else v[:, None], (cs.rows, cs.cols))
        if packed:
            img[..., ch] = plane
        else:
            img[...] = plane[..., None]
    return img


def frame_name(i: int, ext: str) -> str:
    return f"code_{i:03d}.{ext}"


def manifest(cs: CodeSpace, packed: bool, ext: str, roi=None, inverse: bool = True, **extra) -> dict:
    """The frame-folder manifest of docs/FORMATS.md (frames named code_NNN.ext, white, black)."""
    roi = roi or [0, 0, cs.width, cs.height]
    return {
        "format": "graycode-frames/1",
        "width": cs.width,
        "height": cs.height,
        "roi": [int(r) for r in roi],
        "code": cs.to_dict(),
        "packed": packed,
        "frames": [{"file": frame_name(i, ext), "patterns": [list(p) for p in f]}
                   for i, f in enumerate(frame_plan(cs, packed, inverse))],
        "white": f"white.{ext}",
        "black": f"black.{ext}",
        **extra,
    }


def write_pattern_set(out: Path, cs: CodeSpace, packed: bool) -> dict:
    """16-bit PNGs of every frame (code-space size) plus white, black and manifest.json."""
    from ..io import write_json, write_png

    out = Path(out)
    man = manifest(cs, packed, "png")
    full = np.uint16(65535)
    for i, frame in enumerate(frame_plan(cs, packed)):
        write_png(out / frame_name(i, "png"), frame_image(cs, frame, packed).astype(np.uint16) * full)
    write_png(out / "white.png", np.full((cs.rows, cs.cols, 3), full, np.uint16))
    write_png(out / "black.png", np.zeros((cs.rows, cs.cols, 3), np.uint16))
    write_json(out / "manifest.json", man)
    return man
