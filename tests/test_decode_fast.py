"""The fast decoder's shortcuts give what the plain computation gives, to the bit (bench/decode_speed.py times them
against the decoder before them)."""
import numpy as np
import pytest
from test_graycode import degrade, synth_frames

from matting_render.matte import decode as dec
from matting_render.matte.graycode import CodeSpace


def same(a, b) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("flow", "valid", "rho", "mask"))


@pytest.mark.parametrize("n", [1, 2, 3, 20, 21, 24, 25, 26])
def test_median_network_is_numpys_median_to_the_bit(n):
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 9, 1000)).astype(np.float32)
    x[:, :, :300] = np.round(x[:, :, :300])   # ties
    zero = rng.random(x.shape) < 0.2
    x[zero] = rng.choice(np.array([0.0, -0.0], np.float32), zero.sum())   # signed zeros
    assert np.array_equal(dec.median0(x).view(np.uint32), np.median(x, axis=0).view(np.uint32))
    x[rng.integers(n), 4, :] = np.nan
    assert np.array_equal(dec.median0(x), np.median(x, axis=0), equal_nan=True)


def scene(packed: bool, noisy_rows: int = 0):
    cs = CodeSpace(48, 36, subpixel=4, margin=8)
    v, u = np.mgrid[0:36, 0:48].astype(np.float64)
    man, frames = synth_frames(cs, packed, np.stack([3 * np.sin(v / 7.0), 2 * np.cos(u / 5.0)], -1))
    if noisy_rows:
        noisy = degrade(frames, np.random.default_rng(0), blur_sigma=0.5, contrast=0.9, offset=0.05, noise=0.01)
        for k in frames:
            frames[k][-noisy_rows:] = noisy[k][-noisy_rows:]
    return man, frames


@pytest.mark.parametrize("packed", [False, True])
@pytest.mark.parametrize("noisy_rows", [0, 3])
def test_row_blocks_decode_as_the_whole_image(monkeypatch, packed, noisy_rows):
    """Exact frames are read in row blocks; noise in the last block sends the decoder back over the whole image."""
    man, frames = scene(packed, noisy_rows)
    monkeypatch.setattr(dec, "BLOCK_PIXELS", 1 << 30)
    whole = dec.decode(man, frames)
    monkeypatch.setattr(dec, "BLOCK_PIXELS", 1)   # one row per block
    assert same(dec.decode(man, frames), whole)


def test_exact_frames_never_reach_the_noise_estimate(monkeypatch):
    def refuse(*_args, **_kw):
        raise AssertionError("noise machinery on exact frames")

    for packed in (False, True):
        clean = scene(packed)
        monkeypatch.setattr(dec, "residual_noise", refuse)
        monkeypatch.setattr(dec, "Noise", refuse)
        dec.decode(*clean)
        with pytest.raises(AssertionError, match="noise machinery"):
            dec.decode(*scene(packed, noisy_rows=3))
        monkeypatch.undo()
