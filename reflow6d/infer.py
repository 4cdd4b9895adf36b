"""Inference API: a trained checkpoint + an RGB image + 2D boxes -> 6D poses (and the predicted mattes).

Used by `reflow6d evaluate` / `predict`. Crops are test-time Dynamic Zoom-In (no jitter), exactly as in training.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from matting_render.errors import InputError


class Predictor:
    """Holds one model; `predict` runs all boxes of an image as one batch."""

    def __init__(self, model, cfg, obj_ids, device="cpu", t_unit: float = 1000.0):
        self.model, self.cfg, self.obj_ids = model, cfg, list(obj_ids)
        self.device, self.t_unit = device, t_unit
        import torch

        # NHWC convolutions: about 1.4x faster on the CPU (oneDNN) and on tensor cores; weights are unchanged
        self.model.eval().to(memory_format=torch.channels_last)

    @classmethod
    def from_checkpoint(cls, path, device: str = "cpu") -> Predictor:
        import torch

        from .config import config_from_checkpoint
        from .model import ReFlow6D

        path = Path(path)
        if not path.is_file():
            raise InputError(path, "checkpoint not found")
        try:
            st = torch.load(path, map_location=device, weights_only=True)
        except Exception as e:  # truncated or foreign file
            raise InputError(path, f"cannot read checkpoint ({e})") from None
        if not isinstance(st, dict) or {"config", "obj_ids", "state_dict"} - set(st):
            raise InputError(path, "not a reflow6d checkpoint (needs config, obj_ids, state_dict)")
        cfg = config_from_checkpoint(st["config"], path)
        model = ReFlow6D(cfg.model, cfg.data.input_res)
        model.load_state_dict(st["state_dict"])
        model.to(device)
        p = cls(model, cfg, st["obj_ids"], device, float(st.get("t_unit", 1000.0)))
        p.iteration = int(st.get("iteration", 0))
        return p

    def predict(self, rgb: np.ndarray, K: np.ndarray, boxes: list, obj_ids: list[int]) -> list[dict]:
        """rgb HxWx3 uint8 RGB, K 3x3, boxes [(x, y, w, h)] px (BOP bbox_visib style), one obj_id per box.
        Returns per box {"R" 3x3 float64, "t" (3,) mm, "score", "time" s, "maps": {"mask" hxw, "flow" hxwx2
        (output-map pixels), "rho" hxw}} (maps absent from the model, e.g. the geometric baseline's flow, are 0/1)."""
        import torch

        from .data import crop_for_inference
        from .model import decode_pose

        if len(boxes) != len(obj_ids):
            raise ValueError("predict: one obj_id per box")
        unknown = [o for o in obj_ids if int(o) not in self.obj_ids]
        if unknown:
            raise InputError("obj_ids", f"objects {unknown} not in this checkpoint (trained on {self.obj_ids})")
        if not boxes:
            return []
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InputError("rgb", f"expected HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
        t0 = time.perf_counter()
        N, n = self.cfg.data.input_res, self.cfg.data.input_res // 4
        crops = [crop_for_inference(rgb, b, N, self.cfg.data.pad_scale) for b in boxes]
        H, W = rgb.shape[:2]
        coords = []
        from .data import crop_pixel_to_image

        for _, c, s, _ in crops:
            coords.append((crop_pixel_to_image(n, c, s) / np.array([W, H])).transpose(2, 0, 1))
        f = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32, device=self.device)  # noqa: E731
        img = f([c[0] for c in crops])
        B = len(boxes)
        Kt = torch.as_tensor(np.asarray(K, np.float64), dtype=torch.float32, device=self.device).expand(B, 3, 3)
        with torch.inference_mode():
            out = self.model(img.contiguous(memory_format=torch.channels_last), f(coords))
            R, t = decode_pose(out, Kt, f([c[1] for c in crops]), f([c[3] for c in crops]),
                               f([np.float64(c[2]) for c in crops]), n, self.t_unit)
        dt = (time.perf_counter() - t0) / B
        mask = out["mask"][:, 0].cpu().numpy()
        flow = (out["flow"].permute(0, 2, 3, 1).cpu().numpy() * n if "flow" in out
                else np.zeros(mask.shape + (2,), np.float32))
        rho = out["rho"][:, 0].cpu().numpy() if "rho" in out else np.ones_like(mask)
        res = []
        for b in range(B):
            fg = mask[b] > 0.5
            res.append({"R": R[b].cpu().numpy().astype(np.float64), "t": t[b].cpu().numpy().astype(np.float64),
                        "score": float(mask[b][fg].mean()) if fg.any() else 0.0, "time": dt,
                        "maps": {"mask": mask[b], "flow": flow[b], "rho": rho[b]}})
        return res
