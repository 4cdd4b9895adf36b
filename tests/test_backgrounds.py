"""Backgrounds: seeded and deterministic, textured, sRGB and linear related by the transfer functions, photos
cropped to the requested size, clear errors for an empty folder."""
import numpy as np
import pytest

from matting_render import io
from matting_render.backgrounds import (
    BackgroundSource,
    linear_to_srgb,
    photo_background_srgb,
    procedural_background_srgb,
    srgb_to_linear,
)
from matting_render.errors import InputError


def test_procedural_is_seeded_textured_and_in_range():
    a = procedural_background_srgb(40, 30, np.random.default_rng(5))
    assert a.shape == (30, 40, 3) and a.dtype == np.float32 and 0 <= a.min() and a.max() <= 1
    assert np.array_equal(a, procedural_background_srgb(40, 30, np.random.default_rng(5)))
    assert not np.array_equal(a, procedural_background_srgb(40, 30, np.random.default_rng(6)))
    kinds = [procedural_background_srgb(64, 48, np.random.default_rng(s)) for s in range(12)]
    assert all(k.std() > 0.05 for k in kinds)       # detail everywhere: refraction shows


def test_transfer_functions_invert_each_other_and_match_the_standard():
    x = np.linspace(0, 1, 101, dtype=np.float32)
    assert np.allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-5)
    assert np.isclose(srgb_to_linear(np.float32(0.5)), 0.21404, atol=1e-4)     # IEC 61966-2-1
    src = BackgroundSource()
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    assert np.allclose(src.linear(20, 10, rng_a), srgb_to_linear(src.srgb(20, 10, rng_b)))


def test_photos_are_cropped_and_resized(tmp_path):
    img = np.zeros((60, 200, 3), np.uint8)
    img[:, 100:] = 255
    io.write_png(tmp_path / "a.png", img)
    out = photo_background_srgb([tmp_path / "a.png"], 32, 24, np.random.default_rng(0))
    assert out.shape == (24, 32, 3) and out.min() >= 0.0 and out.max() <= 1.0
    crops = {round(float(photo_background_srgb([tmp_path / "a.png"], 32, 24, np.random.default_rng(s)).mean()), 2)
             for s in range(20)}
    assert len(crops) > 3                       # random windows, not one fixed crop
    src = BackgroundSource(tmp_path)
    assert src.srgb(32, 24, np.random.default_rng(0)).shape == (24, 32, 3)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        BackgroundSource(tmp_path / "empty")
    with pytest.raises(InputError, match="not found"):
        BackgroundSource(tmp_path / "missing")
