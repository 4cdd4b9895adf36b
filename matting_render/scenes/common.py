"""What every kind's sampler uses: a model's extent and surface samples (`ModelGeom`) and the visibility test of
posed points against the bounding spheres of nearer bodies."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import project


@dataclass
class ModelGeom:
    """What the sampler needs to know of a model: surface samples and its extent (mm, model frame)."""
    points: np.ndarray     # (N, 3)
    radius: float          # bounding-sphere radius about the origin
    min_z: float           # lowest model z (the bottom when upright)


def model_geom(mesh, n_points: int = 1500) -> ModelGeom:
    v = np.asarray(mesh.vertices, np.float64)
    step = max(1, len(v) // n_points)
    return ModelGeom(v[::step], float(np.linalg.norm(v, axis=1).max()), float(v[:, 2].min()))


def visible_fraction(K, width, height, X: np.ndarray, occluders: list[tuple[np.ndarray, float]]) -> float:
    """Fraction of camera-frame points X that project inside the image and in front of every occluder sphere."""
    if (X[:, 2] <= 1.0).any():
        return 0.0
    uv = project(K, X)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= height - 0.5)
    d = X / np.linalg.norm(X, axis=1, keepdims=True)
    for c, r in occluders:
        along = d @ c                                   # ray parameter of the closest approach to the centre
        miss2 = np.sum(c * c) - along ** 2
        hit = (miss2 < r * r) & (along - np.sqrt(np.maximum(r * r - miss2, 0)) < np.linalg.norm(X, axis=1))
        inside &= ~hit
    return float(inside.mean())
