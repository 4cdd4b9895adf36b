"""The matte and its files, one owner: `Matte` (what decode makes, what bop reads), the reading of a BOP instance's
flow and rho EXRs (their writers: dataset/instance_files.py, as maps.MAPS names them), and the folder
`decode-graycode` writes (formats: docs/FORMATS.md)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import read_flow_exr, read_gray_exr, write_flow_exr, write_gray_exr


@dataclass
class Matte:
    """Full-image matte. flow (H, W, 2) px = q - p, 0 where invalid; valid/mask bool; rho in [0, 1]."""

    flow: np.ndarray
    valid: np.ndarray
    rho: np.ndarray
    mask: np.ndarray
    screen: object = None   # decode.ScreenMap: the object-free screen map a photo was decoded with
    # decode's every precision (docs/FORMATS.md, "Precision"): flow (H, W, 2) wherever decoded (valid or coarse),
    # precision (H, W, 2) px per axis, decoded bool; None for a matte not decoded from frames
    coarse_flow: np.ndarray | None = None
    precision: np.ndarray | None = None
    decoded: np.ndarray | None = None

    @classmethod
    def empty(cls, width: int, height: int) -> Matte:
        return cls(np.zeros((height, width, 2), np.float32), np.ones((height, width), bool),
                   np.ones((height, width), np.float32), np.zeros((height, width), bool))


def read_matte_exrs(flow_path, rho_path, mask: np.ndarray) -> Matte:
    """The matte of a flow and a rho EXR and its amodal mask (bop.read_matte checks the sizes)."""
    flow, valid = read_flow_exr(flow_path)
    return Matte(flow, valid, read_gray_exr(rho_path), mask)


def write_matte(out, matte: Matte, previews: bool = True) -> list[Path]:
    """A decoded folder (decode-graycode): flow.exr (R dx, G dy, B valid), rho.exr (Y), mask.exr (Y), when the
    matte has them flow_coarse.exr (R dx, G dy, B decoded) and uncertainty.exr (R, G px, B decoded), and PNG
    previews."""
    from ..io import write_png
    from .flowviz import flow_to_color

    out = Path(out)
    write_flow_exr(out / "flow.exr", matte.flow, matte.valid)
    write_gray_exr(out / "rho.exr", matte.rho)
    write_gray_exr(out / "mask.exr", matte.mask.astype(np.float32))
    paths = [out / "flow.exr", out / "rho.exr", out / "mask.exr"]
    if matte.precision is not None:
        write_flow_exr(out / "flow_coarse.exr", matte.coarse_flow, matte.decoded)
        write_flow_exr(out / "uncertainty.exr", matte.precision, matte.decoded)
        paths += [out / "flow_coarse.exr", out / "uncertainty.exr"]
    if previews:
        write_png(out / "flow.png", flow_to_color(matte.flow, matte.valid))
        write_png(out / "rho.png", (np.clip(matte.rho, 0, 1) * 255 + 0.5).astype(np.uint8))
        write_png(out / "mask.png", matte.mask.astype(np.uint8) * 255)
        paths += [out / "flow.png", out / "rho.png", out / "mask.png"]
    return paths
