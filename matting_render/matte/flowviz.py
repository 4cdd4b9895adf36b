"""Flow pictures: the Middlebury colour wheel (Baker et al. 2011), hue = direction, saturation = magnitude."""
from __future__ import annotations

import numpy as np


def colorwheel() -> np.ndarray:
    """(55, 3) uint8-valued floats: red-yellow-green-cyan-blue-magenta transitions of the Middlebury wheel."""
    segments = [(15, (255, 0, 0), (255, 255, 0)), (6, (255, 255, 0), (0, 255, 0)),
                (4, (0, 255, 0), (0, 255, 255)), (11, (0, 255, 255), (0, 0, 255)),
                (13, (0, 0, 255), (255, 0, 255)), (6, (255, 0, 255), (255, 0, 0))]
    rows = []
    for n, a, b in segments:
        f = np.arange(n)[:, None] / n
        rows.append(np.asarray(a) * (1 - f) + np.asarray(b) * f)
    return np.concatenate(rows).astype(np.float64)


def flow_to_color(flow: np.ndarray, valid: np.ndarray | None = None, max_flow: float | None = None) -> np.ndarray:
    """HxWx2 flow -> HxWx3 uint8 RGB. Magnitudes are scaled by max_flow (default: the largest valid one);
    invalid pixels are black."""
    flow = np.asarray(flow, np.float64)
    valid = np.ones(flow.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    mag = np.hypot(flow[..., 0], flow[..., 1])
    if max_flow is None:
        max_flow = float(mag[valid].max()) if valid.any() else 1.0
    max_flow = max(max_flow, 1e-9)
    wheel = colorwheel()
    n = len(wheel)
    angle = np.arctan2(-flow[..., 1], -flow[..., 0]) / np.pi  # in [-1, 1]
    k = (angle + 1) / 2 * (n - 1)
    k0 = np.floor(k).astype(int)
    k1 = (k0 + 1) % n
    f = (k - k0)[..., None]
    col = ((1 - f) * wheel[k0] + f * wheel[k1]) / 255.0
    r = np.clip(mag / max_flow, 0, 1)[..., None]
    col = 1 - r * (1 - col)  # saturation grows with magnitude; zero flow is white
    col[~valid] = 0
    return (col * 255 + 0.5).astype(np.uint8)


def wheel_legend(size: int = 64) -> np.ndarray:
    """A colour-wheel key: the colour of flow (x, y) for a disc of radius size/2."""
    c = (size - 1) / 2
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    flow = np.stack([x - c, y - c], -1)
    inside = np.hypot(*(flow.transpose(2, 0, 1))) <= c
    img = flow_to_color(flow, inside, max_flow=c)
    img[~inside] = 255
    return img
