"""TOM-Net's compositing (eq. 8) in torch, differentiable: matting_render.tools.composite's twin (same argument
order and units, same tests). The compositing loss (reflow6d.losses) and the background replacement of training
crops (reflow6d.data) use it."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def composite_torch(background, flow, rho, mask):
    """matting_render.composite.composite in torch, differentiable (bilinear grid_sample, border replicated),
    same argument order and units: background (B,3,h,w), flow (B,2,h,w) in pixels of these maps, rho and mask
    (B,1,h,w). C = (1 - m) B + m rho B(p + flow)."""
    _, _, h, w = background.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=background.dtype, device=background.device),
                            torch.arange(w, dtype=background.dtype, device=background.device), indexing="ij")
    # align_corners=False: pixel u maps to (2u + 1) / w - 1
    look_at = torch.stack([xs, ys])[None] + flow
    grid = torch.stack([(2 * look_at[:, 0] + 1) / w - 1, (2 * look_at[:, 1] + 1) / h - 1], dim=-1)
    look = F.grid_sample(background, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return (1 - mask) * background + mask * rho * look
