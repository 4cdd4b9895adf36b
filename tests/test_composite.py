"""TOM-Net compositing, numpy (renders, composites) and torch (the training loss): the same exact answers for
known mattes from both, and agreement on a random matte; PSNR / SSIM basics."""
import numpy as np
import pytest
import torch

from matting_render.tools.composite import composite, psnr, ssim
from reflow6d.composite import composite_torch


def _torch_composite(background, flow, rho, mask):
    """composite_torch on HxW numpy inputs (one image), back to HxWx3 numpy."""
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
    C = composite_torch(t(background).permute(2, 0, 1)[None], t(flow).permute(2, 0, 1)[None], t(rho)[None, None],
                        t(mask)[None, None])
    return C[0].permute(1, 2, 0).numpy()


IMPLEMENTATIONS = pytest.mark.parametrize("composite", [composite, _torch_composite], ids=["numpy", "torch"])


def _bg(h=20, w=30):
    rng = np.random.default_rng(0)
    return rng.uniform(0, 1, (h, w, 3)).astype(np.float32)


@IMPLEMENTATIONS
def test_identity_and_outside_mask(composite):
    B = _bg()
    flow = np.zeros((20, 30, 2), np.float32)
    mask = np.zeros((20, 30), bool)
    mask[5:10, 5:15] = True
    rho = np.full((20, 30), 0.5, np.float32)
    C = composite(B, flow, rho, mask)
    assert np.array_equal(C[~mask], B[~mask])                 # untouched outside the object
    assert np.allclose(C[mask], 0.5 * B[mask])                # attenuated in place inside


@IMPLEMENTATIONS
def test_integer_and_half_pixel_flow(composite):
    B = _bg()
    mask = np.zeros((20, 30), bool)
    mask[5:10, 5:15] = True
    flow = np.zeros((20, 30, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0                    # q = p + (3, -2)
    C = composite(B, flow, np.ones((20, 30), np.float32), mask)
    assert np.allclose(C[5:10, 5:15], B[3:8, 8:18], atol=1e-6)
    flow[..., 0], flow[..., 1] = 0.5, 0.0                     # bilinear: mean of the two neighbours
    C = composite(B, flow, np.ones((20, 30), np.float32), mask)
    assert np.allclose(C[5:10, 5:15], 0.5 * (B[5:10, 5:15] + B[5:10, 6:16]), atol=1e-6)
    flow[..., 0] = -100.0                                     # beyond the border: edge pixels repeat
    C = composite(B, flow, np.ones((20, 30), np.float32), mask)
    assert np.allclose(C[5:10, 5:15], B[5:10, 0:1].repeat(10, 1), atol=1e-6)


def test_numpy_and_torch_agree_on_a_random_matte():
    rng = np.random.default_rng(2)
    B = _bg()
    flow = rng.normal(0, 3, (20, 30, 2)).astype(np.float32)
    rho = rng.uniform(0.3, 1, (20, 30)).astype(np.float32)
    mask = rng.uniform(size=(20, 30)) < 0.6
    diff = np.abs(composite(B, flow, rho, mask) - _torch_composite(B, flow, rho, mask))
    # cv2.remap quantises bilinear weights to 1/32 px: on a background of slope <= 1 per px that is <= 1/64
    assert diff.max() < 1 / 64 + 1e-5 and diff.mean() < 3e-3


def test_psnr_ssim():
    a = _bg()
    assert psnr(a, a) == float("inf") and np.isclose(ssim(a, a), 1.0)
    b = a + 0.01
    assert np.isclose(psnr(a, b), 40.0, atol=1e-3)            # MSE 1e-4
    assert ssim(a, np.clip(a + np.random.default_rng(1).normal(0, 0.2, a.shape), 0, 1)) < 0.9
