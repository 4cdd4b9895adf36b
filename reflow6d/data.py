"""BOP loader with refractive mattes, Dynamic Zoom-In crops and training targets.

Crops are one affine map per instance (pixel-centre convention of ../shared/CONVENTIONS.md):
    crop(p) = s * (p - c) + (res - 1) / 2,   s = res / side,
applied with cv2.warpAffine (images bilinear, masks and maps nearest). A crop scales every length by s, so the flow
(full-image pixels on disk) becomes s * flow in the crop's pixels; in the targets it is stored in units of the
output map side (flow_out_px / out_res), which is what the network regresses and what `grid_sample` needs.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from matting_render import bop, io
from matting_render.backgrounds import BackgroundSource, linear_to_srgb
from matting_render.composite import composite
from matting_render.errors import InputError

from . import geometry
from .config import DataConfig, ModelConfig

T_UNIT = 1000.0  # SITE depth is computed from t in metres (t_mm / T_UNIT): dz is then O(1)
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


@dataclass
class ObjectModel:
    obj_id: int
    points: np.ndarray    # (n_model_points, 3) mm, surface samples
    fps: np.ndarray       # (n_regions, 3) mm, farthest-point samples (region centres)
    info: dict            # models_info entry
    xyz_min: np.ndarray   # (3,)
    xyz_size: np.ndarray  # (3,)


# ------------------------------------------------------------------------------------------------ dataset index
def load_instances(root, split: str, obj_ids, min_visib: float) -> list[bop.Instance]:
    """Every instance of `obj_ids` in DATASET/split whose visible fraction is at least `min_visib` (and whose
    visible box is not empty)."""
    out = [i for i in bop.instances(root, split, obj_ids, min_visib) if i.info.get("bbox_visib", [0, 0, 0])[2] > 0]
    if not out:
        raise InputError(Path(root) / split, f"no instances of objects {list(obj_ids)} with visib_fract >= "
                                             f"{min_visib}")
    return out


def farthest_point_sampling(pts: np.ndarray, n: int, start: np.ndarray) -> np.ndarray:
    """n points of `pts` by farthest-point sampling, seeded at the point nearest `start` (GDR-Net: bbox centre)."""
    d = np.linalg.norm(pts - start, axis=1)
    idx = [int(np.argmin(d))]
    d = np.linalg.norm(pts - pts[idx[0]], axis=1)
    for _ in range(n - 1):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(pts - pts[idx[-1]], axis=1))
    return pts[idx]


def object_models(root, obj_ids, n_points: int, n_regions: int, seed: int = 0) -> dict[int, ObjectModel]:
    """Surface samples and region centres (farthest-point sampling) of each object, for targets and losses."""
    import trimesh

    info = bop.read_models_info(root)
    models = {}
    for oid in obj_ids:
        mesh = bop.read_model(root, oid)
        pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
        pts = np.asarray(pts, np.float64)
        lo, hi = mesh.bounds
        fps = farthest_point_sampling(pts, n_regions, (lo + hi) / 2)
        models[oid] = ObjectModel(oid, pts, fps, bop.model_info(info, oid, root), lo.astype(np.float64),
                                  np.maximum(hi - lo, 1e-6).astype(np.float64))
    return models



# ------------------------------------------------------------------------------------------------ crop geometry
def box_center(bbox) -> np.ndarray:
    """Centre of a BOP box (x, y, w, h) covering pixels x..x+w-1 in the pixel-centre frame."""
    x, y, w, h = bbox
    return np.array([x + (w - 1) / 2.0, y + (h - 1) / 2.0])


def dzi_crop(bbox, im_wh, pad_scale: float, rng=None, scale: float = 0.25, shift: float = 0.25):
    """Dynamic Zoom-In: (centre (2,), side) of the square crop; jittered when rng is given."""
    x, y, w, h = bbox
    c = box_center(bbox)
    s = 1.0
    if rng is not None:
        c = c + shift * rng.uniform(-1, 1, 2) * np.array([w, h])
        s = 1.0 + scale * rng.uniform(-1, 1)
    side = min(max(w, h) * s * pad_scale, max(im_wh))
    return c, max(float(side), 1.0)


def crop_matrix(center, side: float, res: int) -> np.ndarray:
    """2x3 affine matrix taking full-image pixels to crop pixels (res x res)."""
    s = res / side
    return np.array([[s, 0.0, (res - 1) / 2.0 - s * center[0]],
                     [0.0, s, (res - 1) / 2.0 - s * center[1]]])


def warp(img: np.ndarray, M: np.ndarray, res: int, nearest: bool, border=0.0) -> np.ndarray:
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    out = cv2.warpAffine(img, M, (res, res), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out[..., None] if img.ndim == 3 and out.ndim == 2 else out


def crop_flow(flow: np.ndarray, M: np.ndarray, res: int) -> np.ndarray:
    """Full-image flow (HxWx2, px) -> crop flow (res x res x 2) in crop pixels: nearest lookup, vectors * s."""
    return warp(flow.astype(np.float32), M, res, nearest=True) * np.float32(M[0, 0])


def crop_pixel_to_image(res: int, center, side: float) -> np.ndarray:
    """Full-image (u, v) of every crop pixel centre -> res x res x 2 (the inverse of crop_matrix)."""
    g = np.arange(res, dtype=np.float64)
    u = (g - (res - 1) / 2.0) * side / res + center[0]
    v = (g - (res - 1) / 2.0) * side / res + center[1]
    return np.stack(np.meshgrid(u, v), axis=-1)


def color_jitter(rgb: np.ndarray, rng) -> np.ndarray:
    """Brightness, contrast, saturation and a small per-channel gain on sRGB floats in [0, 1]."""
    x = rgb * rng.uniform(0.7, 1.3)
    x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean()
    gray = x.mean(axis=2, keepdims=True)
    x = gray + (x - gray) * rng.uniform(0.6, 1.4)
    x = x * rng.uniform(0.92, 1.08, 3).astype(np.float32)
    return np.clip(x, 0, 1).astype(np.float32)


def region_labels(xyz: np.ndarray, mask: np.ndarray, fps: np.ndarray) -> np.ndarray:
    """Per pixel: 1 + index of the nearest region centre to its model coordinate; 0 outside `mask`."""
    lab = np.zeros(mask.shape, np.int64)
    if mask.any():
        p = xyz[mask]
        d = ((p[:, None, :] - fps[None, :, :]) ** 2).sum(-1)
        lab[mask] = np.argmin(d, axis=1) + 1
    return lab


# ------------------------------------------------------------------------------------------------ the dataset
class BOPMatteDataset(torch.utils.data.Dataset):
    """Crops and targets for every instance of `obj_ids` in one split of a BOP folder with mattes."""

    def __init__(self, root, obj_ids, cfg: DataConfig, need_xyz: bool = True,
                 n_regions: int = ModelConfig.n_regions):
        """`n_regions`: the model's (model.n_regions), for the region targets."""
        self.root, self.cfg = Path(root), cfg
        self.obj_ids = list(obj_ids)
        self.instances = load_instances(self.root, cfg.split, self.obj_ids, cfg.min_visib)
        self.models = object_models(self.root, self.obj_ids, cfg.n_model_points, n_regions)
        self.backgrounds = BackgroundSource(cfg.bg_folder or None)
        self.need_xyz = need_xyz
        self._cache: dict[int, dict] = {}
        self._rng = None

    def __len__(self):
        return len(self.instances)

    @property
    def rng(self) -> np.random.Generator:
        # seeded from torch so that torch.manual_seed and DataLoader worker seeds make runs reproducible
        if self._rng is None:
            self._rng = np.random.default_rng(torch.initial_seed() % (2 ** 63))
        return self._rng

    def load_frame(self, i: int) -> dict:
        if i in self._cache:
            return self._cache[i]
        ins = self.instances[i]
        matte = bop.read_matte(ins)   # the amodal mask is not used: the network learns the visible one
        fr = {"rgb": io.to_unit_float(bop.read_rgb(ins)), "mask": bop.read_mask(ins.path("mask_visib")),
              "flow": matte.flow, "valid": matte.valid, "rho": matte.rho, "xyz": bop.read_xyz(ins)}
        if fr["rgb"].shape[:2] != fr["mask"].shape:
            raise InputError(ins.path("rgb"), f"size differs from {ins.path('mask_visib')}")
        if self.cfg.cache:
            self._cache[i] = fr
        return fr

    def __getitem__(self, i: int) -> dict:
        cfg, ins = self.cfg, self.instances[i]
        fr, rng = self.load_frame(i), self.rng
        model = self.models[ins.obj_id]
        H, W = fr["rgb"].shape[:2]
        N = cfg.input_res
        n = N // 4
        bbox = np.asarray(ins.info["bbox_visib"], np.float64)
        center, side = dzi_crop(bbox, (W, H), cfg.pad_scale, rng if cfg.augment else None,
                                cfg.dzi_scale, cfg.dzi_shift)
        M_in, M_out = crop_matrix(center, side, N), crop_matrix(center, side, n)

        rgb = warp(fr["rgb"], M_in, N, nearest=False)
        bg = self.backgrounds.linear(N, N, rng)
        if cfg.augment and rng.random() < cfg.bg_replace:
            m_in = warp(fr["mask"].astype(np.uint8), M_in, N, nearest=True) > 0
            rho_in = warp(fr["rho"], M_in, N, nearest=True, border=1.0)
            rgb = linear_to_srgb(composite(bg, crop_flow(fr["flow"], M_in, N), rho_in, m_in))
        if cfg.augment and rng.random() < cfg.color_jitter:
            rgb = color_jitter(rgb, rng)

        mask = warp(fr["mask"].astype(np.uint8), M_out, n, nearest=True) > 0
        valid = (warp(fr["valid"].astype(np.uint8), M_out, n, nearest=True) > 0) & mask
        flow = crop_flow(fr["flow"], M_out, n) / n
        rho = warp(fr["rho"], M_out, n, nearest=True, border=1.0)
        xyz = warp(fr["xyz"].astype(np.float32), M_out, n, nearest=True)
        has_xyz = mask & (np.abs(xyz).sum(-1) > 0)
        regions = region_labels(xyz, has_xyz, model.fps)
        xyz_n = np.where(has_xyz[..., None], (xyz - model.xyz_min) / model.xyz_size, 0.0)
        coord = crop_pixel_to_image(n, center, side) / np.array([W, H])  # normalised image coordinates

        box_wh = np.array([max(bbox[2], 1.0), max(bbox[3], 1.0)])
        site = geometry.site_encode(ins.t / T_UNIT, ins.K, center, box_wh, side, n)
        img = (rgb - IMAGENET_MEAN) / IMAGENET_STD
        f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
        return {
            "img": f32(img.transpose(2, 0, 1)),
            "mask": f32(mask[None]), "valid": f32(valid[None]), "flow": f32(flow.transpose(2, 0, 1)),
            "rho": f32(rho[None]), "xyz": f32(xyz_n.transpose(2, 0, 1)), "xyz_valid": f32(has_xyz[None]),
            "regions": torch.as_tensor(regions), "coord": f32(coord.transpose(2, 0, 1)),
            "bg": f32(cv2.resize(bg, (n, n), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)),
            "R": f32(ins.R), "t": f32(ins.t), "site": f32(site), "K": f32(ins.K),
            "center": f32(center), "side": torch.tensor(side, dtype=torch.float32), "box_wh": f32(box_wh),
            "obj_index": torch.tensor(self.obj_ids.index(ins.obj_id)), "index": torch.tensor(i),
        }


def crop_for_inference(rgb_u8: np.ndarray, bbox, input_res: int, pad_scale: float):
    """Test-time crop of an RGB uint8 image: (normalised CHW float32 image, centre, side, box_wh)."""
    H, W = rgb_u8.shape[:2]
    center, side = dzi_crop(bbox, (W, H), pad_scale)
    img = warp(io.to_unit_float(rgb_u8), crop_matrix(center, side, input_res), input_res, nearest=False)
    img = ((img - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)
    box_wh = np.array([max(bbox[2], 1.0), max(bbox[3], 1.0)])
    return np.ascontiguousarray(img, np.float32), center, side, box_wh

