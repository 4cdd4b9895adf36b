"""BOP loader with refractive mattes, Dynamic Zoom-In crops, training targets and augmentation.

Crops are one affine map per instance (pixel-centre convention of ../shared/CONVENTIONS.md):
    crop(p) = s * (p - c) + (res - 1) / 2,   s = res / side,
applied with cv2.warpAffine (images bilinear, maps nearest, masks used as alpha antialiased). A crop scales every
length by s, so the flow (full-image pixels on disk) becomes s * flow in the crop's pixels: the flow targets are in
pixels of the output map (s = out_res / side), the units `grid_sample` needs in the compositing loss.
Training crops are centred on the box GDRNPP's BBOX_TYPE names (AMODAL_CLIP by default); docs/FORMATS.md has the
choices (invalid matte pixels in a new background, soft edges, the colour sequence).
A sample is made from a *frame* (the instance's images and matte) and a `CropRecord` (its pose, camera and box):
`BOPMatteDataset` reads whole images from a BOP folder; `reflow6d.pack.PackedDataset` reads windows of them from a
packed file, the same code cutting the same crops (a window is the image seen through `frame_scale`, `frame_offset`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from matting_render import bop, io
from matting_render.backgrounds import BackgroundSource, linear_to_srgb, srgb_to_linear
from matting_render.errors import InputError

from . import geometry
from .config import DataConfig, ModelConfig
from .model import IMAGENET_MEAN, IMAGENET_STD

T_UNIT = 1000.0  # SITE depth is computed from t in metres (t_mm / T_UNIT): dz is then O(1)


@dataclass
class ObjectModel:
    obj_id: int
    points: np.ndarray    # (n_model_points, 3) mm, surface samples
    fps: np.ndarray       # (n_regions, 3) mm, farthest-point samples (region centres)
    info: dict            # models_info entry
    xyz_min: np.ndarray   # (3,)
    xyz_size: np.ndarray  # (3,)
    # {max_sym_disc_step: get_symmetry_transformations(info, step)} computed beforehand (a pack stores them: the
    # learner machine has no scipy, which sampling a continuous symmetry needs)
    symmetries: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ dataset index
def load_instances(root, split: str, obj_ids, min_visib: float) -> list[bop.Instance]:
    """Every instance of `obj_ids` in DATASET/split whose visible fraction is above `min_visib` (GDRNPP's
    FILTER_VISIB_THR: `visib_fract > thr` is kept) and whose visible box is not empty."""
    out = [i for i in bop.instances(root, split, obj_ids)
           if i.visib_fract > min_visib and i.info.get("bbox_visib", [0, 0, 0])[2] > 0]
    if not out:
        raise InputError(Path(root) / split, f"no instances of objects {list(obj_ids)} with visib_fract > "
                                             f"{min_visib}")
    return out


def training_box(ins: bop.Instance, bbox_type: str) -> np.ndarray:
    """The box (x, y, w, h) a training crop is centred on, GDRNPP's MODEL.BBOX_TYPE: `amodal_clip` the amodal
    `bbox_obj` clipped to the image, `amodal` bbox_obj as it is, `visib` bbox_visib (scene_gt_info.json)."""
    key = "bbox_visib" if bbox_type == "visib" else "bbox_obj"
    if key not in ins.info:
        raise InputError(ins.json_path("scene_gt_info"), f"image {ins.im_id} instance {ins.gt_index}: no {key} "
                                                         f"(data.bbox_type {bbox_type})")
    x, y, w, h = (float(v) for v in ins.info[key])
    if bbox_type == "amodal_clip":   # pixels x..x+w-1 kept inside columns 0..W-1 (rows likewise)
        x2, y2 = min(x + w, float(ins.width)), min(y + h, float(ins.height))
        x, y = max(x, 0.0), max(y, 0.0)
        w, h = max(x2 - x, 0.0), max(y2 - y, 0.0)
    return np.array([x, y, w, h])


def farthest_point_sampling(pts: np.ndarray, n: int, center=None) -> np.ndarray:
    """n points of `pts`, GDRN's farthest_point_sampling_init_center: the bbox centre (of `pts`, or `center`)
    seeds the distances but is not returned, so the first sample is the point farthest from it and each next one
    the point farthest from the centre and every sample so far."""
    c = (pts.min(0) + pts.max(0)) / 2 if center is None else np.asarray(center, np.float64)
    d = np.linalg.norm(pts - c, axis=1)
    idx = []
    for _ in range(n):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(pts - pts[idx[-1]], axis=1))
    return pts[idx]


def object_models(root, obj_ids, n_points: int, n_regions: int, seed: int = 0) -> dict[int, ObjectModel]:
    """Surface samples and region centres (farthest-point sampling) of each object, for targets and losses."""
    import trimesh

    info = bop.read_models_info(root)
    models = {}
    for oid in obj_ids:
        entry, mesh = bop.read_model_and_info(root, info, oid)
        pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
        pts = np.asarray(pts, np.float64)
        lo, hi = mesh.bounds
        fps = farthest_point_sampling(pts, n_regions, (lo + hi) / 2)   # GDRN: the model's bbox centre
        models[oid] = ObjectModel(oid, pts, fps, entry, lo.astype(np.float64),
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


def warp(img: np.ndarray, M: np.ndarray, res, nearest: bool, border=0.0) -> np.ndarray:
    """img through the 2x3 affine M into res x res pixels (res an int) or (width, height) (a tuple)."""
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    size = (res, res) if np.isscalar(res) else tuple(int(v) for v in res)
    out = cv2.warpAffine(img, M, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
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


def warp_soft(mask: np.ndarray, center, side: float, res: int) -> np.ndarray:
    """A binary full-image mask -> the fraction of each crop pixel it covers (res x res float32 in [0, 1]): a
    bilinear warp at k times the crop resolution (k = ceil(side / res): no supersample larger than an image
    pixel), area-averaged down to res. Antialiased edges whether the crop enlarges or shrinks the image."""
    k = max(1, int(np.ceil(side / res - 1e-9)))
    a = warp(np.asarray(mask, np.float32), crop_matrix(center, side, res * k), res * k, nearest=False)
    if k > 1:
        a = cv2.resize(a, (res, res), interpolation=cv2.INTER_AREA)
    return np.clip(a, 0.0, 1.0)


def replace_background(rgb: np.ndarray, bg_linear: np.ndarray, flow: np.ndarray, rho: np.ndarray,
                       alpha: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """A new background through the GT matte at crop resolution (TOM-Net eq. 8 with a soft alpha); sRGB in
    [0, 1] in and out, compositing in linear radiance. `alpha`: coverage of the object's visible mask; `invalid`:
    coverage of its invalid part (mask & ~valid, <= alpha); flow in crop pixels. A valid object pixel shows
    rho * B(p + flow). An invalid one sends its ray nowhere on the screen (total internal reflection, a ray that
    misses the screen): what it shows does not depend on the screen, so it keeps the original image's pixel I:
        C = (1 - alpha) B + (alpha - invalid) rho B(p + flow) + invalid I."""
    from .composite import composite_torch

    inv = np.asarray(invalid, np.float32)
    chw = lambda a: torch.from_numpy(np.ascontiguousarray(np.atleast_3d(a).transpose(2, 0, 1), np.float32))[None]  # noqa: E731
    c = composite_torch(chw(bg_linear), chw(flow), chw(rho), chw(alpha - inv))[0].permute(1, 2, 0).numpy()
    return linear_to_srgb(c + inv[..., None] * (srgb_to_linear(rgb) - bg_linear))


# GDRNPP's colour sequence (COLOR_AUG_CODE of its convnext configs, imgaug on uint8 images; INPUT.COLOR_AUG_PROB
# 0.8): each step is Sometimes(p, ...), the steps in a random order. Values are sRGB floats in [0, 1] here.
ADD_LIMIT = 25 / 255      # Add((-25, 25))
NOISE_STD = 10 / 255      # AdditiveGaussianNoise(scale=10)
BLUR_SIGMA = 3.0          # GaussianBlur((0, 3)), px at GDRNPP's 256 px input; scaled with input_res


def coarse_dropout(x: torch.Tensor, p: float = 0.2, size: float = 0.05) -> torch.Tensor:
    """imgaug's CoarseDropout(p, size_percent), which kornia lacks: a mask drawn at `size` of the image's
    resolution (each cell dropped with probability p, all channels), upsampled nearest, sets pixels to 0."""
    h, w = x.shape[-2:]
    keep = (torch.rand(x.shape[0], 1, max(1, round(h * size)), max(1, round(w * size))) >= p).to(x.dtype)
    return x * torch.nn.functional.interpolate(keep, size=(h, w), mode="nearest")


@functools.lru_cache(maxsize=4)
def color_sequence(res: int) -> tuple:
    """(probability, op) per step of GDRNPP's sequence for res x res crops; the ops are kornia's (p = 1 inside:
    the probability is drawn by `color_augment`), where kornia has no equivalent the nearest one it has."""
    import kornia.augmentation as KA

    sigma = BLUR_SIGMA * res / 256
    jitter = lambda **kw: KA.ColorJitter(**kw, p=1.0)  # noqa: E731  torchvision / PIL ImageEnhance formulas
    return (
        (0.5, coarse_dropout),                                                   # CoarseDropout(p=0.2, 5 %)
        (0.4, KA.RandomGaussianBlur(2 * int(np.ceil(3 * sigma)) + 1, (1e-3, sigma), p=1.0)),  # GaussianBlur
        (0.3, KA.RandomSharpness((0.0, 50.0), p=1.0)),                          # pillike.EnhanceSharpness
        (0.3, jitter(contrast=(0.2, 50.0))),                                    # pillike.EnhanceContrast
        (0.5, jitter(brightness=(0.1, 6.0))),                                   # pillike.EnhanceBrightness
        (0.3, jitter(saturation=(0.0, 20.0))),                                  # pillike.EnhanceColor
        (0.5 * 0.7, KA.RandomBrightness((1 - ADD_LIMIT, 1 + ADD_LIMIT), p=1.0)),  # Add, shared ...
        (0.5 * 0.3, KA.RandomRGBShift(ADD_LIMIT, ADD_LIMIT, ADD_LIMIT, p=1.0)),   # ... and per_channel=0.3
        (0.3 * 0.2, KA.RandomInvert(p=1.0)),             # Invert(0.2, per_channel): as many channels on average
        (0.5, jitter(brightness=(0.6, 1.4))),            # Multiply(per_channel=0.5): kornia has shared only
        (0.5, jitter(brightness=(0.6, 1.4))),            # Multiply((0.6, 1.4))
        (0.1, KA.RandomGaussianNoise(std=NOISE_STD, p=1.0)),                   # AdditiveGaussianNoise
        (0.5, jitter(contrast=(0.5, 2.2))),              # LinearContrast: about the mean, not mid-grey
        (0.5, jitter(saturation=(0.0, 1.0))),            # Grayscale(alpha=(0, 1))
    )


def check_color_ops(cfg: DataConfig) -> None:
    """Before training: the colour sequence needs kornia (the learner machine may lack it): one line, not a
    failure in the first batch."""
    if cfg.augment and cfg.color_jitter > 0:
        try:
            import kornia.augmentation  # noqa: F401
        except ImportError:
            raise InputError("data.color_jitter", f"{cfg.color_jitter}: GDRNPP's colour sequence needs kornia, "
                                                  "which does not import here; install it or set "
                                                  "data.color_jitter=0") from None


def color_augment(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """GDRNPP's colour sequence on an sRGB crop (HxWx3 float in [0, 1]), reproducible from `rng` alone: kornia
    draws from torch's global generator, which is forked, seeded from `rng` and restored around the call."""
    steps = color_sequence(rgb.shape[0])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(rng.integers(2 ** 63 - 1)))
        x = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1), np.float32))[None]
        for i in torch.randperm(len(steps)).tolist():
            p, op = steps[i]
            if float(torch.rand(())) < p:
                x = op(x).clamp(0.0, 1.0)
    return x[0].permute(1, 2, 0).numpy().astype(np.float32)


def region_labels(xyz: np.ndarray, mask: np.ndarray, fps: np.ndarray) -> np.ndarray:
    """Per pixel: 1 + index of the nearest region centre to its model coordinate; 0 outside `mask`."""
    lab = np.zeros(mask.shape, np.int64)
    if mask.any():
        p = xyz[mask]
        d = ((p[:, None, :] - fps[None, :, :]) ** 2).sum(-1)
        lab[mask] = np.argmin(d, axis=1) + 1
    return lab


# ------------------------------------------------------------------------------------------------ the dataset
SAMPLE_FILES = ("rgb", "mask_visib", "mask", "flow", "rho", "xyz")   # what load_frame reads


def check_files(instances: list[bop.Instance]) -> None:
    """Every file a sample reads, checked before the first iteration: a split without flow/ (or with one file
    lost) is one line naming the first missing file and how many are missing, not a failure mid-training."""
    missing = [(kind, ins.path(kind)) for ins in instances for kind in SAMPLE_FILES if not ins.path(kind).is_file()]
    if missing:
        kinds = sorted({k for k, _ in missing})
        raise InputError(missing[0][1], f"file not found ({len(missing)} of the split's "
                                        f"{len(instances) * len(SAMPLE_FILES)} sample files are missing, kinds: "
                                        f"{', '.join(kinds)}); render the mattes with matting-render")


class BackgroundBank:
    """Training backgrounds (linear RGB, N x N) from `source` (matting_render.backgrounds.BackgroundSource) at the
    cost of a look-up: `size` entries, entry k a pure function of k (drawn from its own generator on first use, so
    a resumed run and every loader worker see the same bank), each drawn in one of its 8 flips and quarter turns.
    A procedural texture costs about 20 ms at 128 px, most of a sample's loading time; size 0: a fresh background
    from the sample's own generator every time (as before the bank)."""

    def __init__(self, source, size: int):
        self.source, self.size = source, size
        self._entries: dict[tuple[int, int], np.ndarray] = {}

    def linear(self, N: int, rng: np.random.Generator) -> np.ndarray:
        if not self.size:
            return self.source.linear(N, N, rng)
        k, turn = int(rng.integers(self.size)), int(rng.integers(8))
        if (k, N) not in self._entries:
            self._entries[(k, N)] = self.source.linear(N, N, np.random.default_rng([BANK_SEED, k, N]))
        img = np.rot90(self._entries[(k, N)], turn % 4)
        return np.ascontiguousarray(img[:, ::-1] if turn >= 4 else img)


BANK_SEED = 20261220      # the bank's own stream, apart from the augmentation's


@dataclass
class CropRecord:
    """What a training crop needs of its instance besides the frame."""
    obj_id: int
    R: np.ndarray            # (3, 3) model to camera
    t: np.ndarray            # (3,) mm
    K: np.ndarray            # (3, 3)
    bbox: np.ndarray         # the training box (x, y, w, h), image pixels (training_box)
    image_wh: tuple          # (W, H) of the whole image
    screen: bool             # the RGB shows the object in front of the screen (background replacement allowed)
    frame_scale: float = 1.0                  # frame pixel = frame_scale * image pixel + frame_offset
    frame_offset: np.ndarray = field(default_factory=lambda: np.zeros(2))


class CropDataset(torch.utils.data.Dataset):
    """Zoom-in crops and targets from frames. A subclass sets cfg, obj_ids, models, backgrounds, mean, std and
    gives __len__, load_frame(i) ({"rgb" HxWx3 float [0, 1], "mask" and "valid" bool, "flow" HxWx2 in frame
    pixels, "rho", "xyz" mm, optionally "regions" uint8 labels}) and record(i, frame) (a CropRecord)."""

    cfg: DataConfig
    _rng, _rng_seed = None, None

    @property
    def rng(self) -> np.random.Generator:
        # seeded from torch's seed, so torch.manual_seed makes runs reproducible; drawn anew when that seed changes:
        # each DataLoader worker (its own torch seed, base + worker id) draws its own stream even when the dataset
        # was copied into it with a generator the main process had already used
        seed = torch.initial_seed()
        if self._rng is None or self._rng_seed != seed:
            self._rng, self._rng_seed = np.random.default_rng(seed % (2 ** 63)), seed
        return self._rng

    def __getitem__(self, i: int) -> dict:
        cfg, fr, rng = self.cfg, self.load_frame(i), self.rng
        rec = self.record(i, fr)
        W, H = rec.image_wh
        N = cfg.input_res
        n = N // 4
        center, side = dzi_crop(rec.bbox, (W, H), cfg.pad_scale, rng if cfg.augment else None,
                                cfg.dzi_scale, cfg.dzi_shift)
        # the crop in the frame's pixels (a folder's frame is the image: scale 1, offset 0)
        f_center, f_side = rec.frame_scale * center + rec.frame_offset, rec.frame_scale * side
        rgb, bg = self.input_image(fr, f_center, f_side, rng, screen=rec.screen)
        t = map_targets(fr, self.models[rec.obj_id], f_center, f_side, n)
        coord = crop_pixel_to_image(n, center, side) / np.array([W, H])  # normalised image coordinates
        box_wh = np.array([max(rec.bbox[2], 1.0), max(rec.bbox[3], 1.0)])
        site = geometry.site_encode(rec.t / T_UNIT, rec.K, center, box_wh, side, n)
        img = (rgb - self.mean) / self.std
        f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
        return {
            "img": f32(img.transpose(2, 0, 1)),
            "mask": f32(t["mask"][None]), "valid": f32(t["valid"][None]), "flow": f32(t["flow"].transpose(2, 0, 1)),
            "rho": f32(t["rho"][None]), "xyz": f32(t["xyz"].transpose(2, 0, 1)), "xyz_valid": f32(t["has_xyz"][None]),
            "regions": torch.as_tensor(t["regions"]), "coord": f32(coord.transpose(2, 0, 1)),
            "bg": f32(cv2.resize(bg, (n, n), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)),
            "R": f32(rec.R), "t": f32(rec.t), "site": f32(site), "K": f32(rec.K),
            "center": f32(center), "side": torch.tensor(side, dtype=torch.float32), "box_wh": f32(box_wh),
            "obj_index": torch.tensor(self.obj_ids.index(rec.obj_id)), "index": torch.tensor(i),
        }

    def input_image(self, fr: dict, center, side: float, rng, screen: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(sRGB crop N x N x 3, the linear background N x N x 3 drawn for it): with `augment`, a new background
        through the GT matte (probability bg_replace; only in screen images, where the RGB is the object in front
        of a background the matte explains: a tabletop image keeps its table and clutter), then GDRNPP's colour
        sequence (probability color_jitter). The background is drawn either way: the compositing loss uses it
        (it composites the predicted and the GT matte over it, whatever the image)."""
        cfg, N = self.cfg, self.cfg.input_res
        M = crop_matrix(center, side, N)
        rgb = warp(fr["rgb"], M, N, nearest=False)
        bg = self.backgrounds.linear(N, rng)
        if cfg.augment and rng.random() < cfg.bg_replace and screen:
            alpha = warp_soft(fr["mask"], center, side, N)
            invalid = np.minimum(warp_soft(fr["mask"] & ~fr["valid"], center, side, N), alpha)
            rho = warp(fr["rho"], M, N, nearest=True, border=1.0)
            rgb = replace_background(rgb, bg, crop_flow(fr["flow"], M, N), rho, alpha, invalid)
        if cfg.augment and rng.random() < cfg.color_jitter:
            rgb = color_augment(rgb, rng)
        return rgb, bg


class BOPMatteDataset(CropDataset):
    """Crops and targets for every instance of `obj_ids` in one split of a BOP folder with mattes."""

    def __init__(self, root, obj_ids, cfg: DataConfig, n_regions: int = ModelConfig.n_regions,
                 normalisation=(IMAGENET_MEAN, IMAGENET_STD)):
        """`n_regions`: the model's (model.n_regions), for the region targets; `normalisation`: the backbone's
        (mean, std) of an image in [0, 1] (model.input_normalisation)."""
        self.root, self.cfg = Path(root), cfg
        self.mean, self.std = (np.asarray(v, np.float32) for v in normalisation)
        self.obj_ids = list(obj_ids)
        self.instances = load_instances(self.root, cfg.split, self.obj_ids, cfg.min_visib)
        check_files(self.instances)
        self.models = object_models(self.root, self.obj_ids, cfg.n_model_points, n_regions)
        self.backgrounds = BackgroundBank(BackgroundSource(cfg.bg_folder or None), cfg.bg_bank)
        self._cache: dict[int, dict] = {}

    def __len__(self):
        return len(self.instances)

    def load_frame(self, i: int) -> dict:
        if i in self._cache:
            return self._cache[i]
        ins = self.instances[i]
        matte = bop.read_matte(ins)   # the amodal mask is not used: the network learns the visible one
        fr = {"rgb": io.to_unit_float(bop.read_rgb(ins)), "mask": bop.read_instance_mask(ins, "mask_visib"),
              "flow": matte.flow, "valid": matte.valid, "rho": matte.rho, "xyz": bop.read_xyz(ins)}
        if fr["rgb"].shape[:2] != fr["mask"].shape:
            raise InputError(ins.path("rgb"), f"size differs from {ins.path('mask_visib')}")
        if self.cfg.cache:
            self._cache[i] = fr
        return fr

    def record(self, i: int, frame: dict) -> CropRecord:
        ins = self.instances[i]
        H, W = frame["rgb"].shape[:2]
        return CropRecord(ins.obj_id, ins.R, ins.t, ins.K, training_box(ins, self.cfg.bbox_type), (W, H),
                          not ins.keeps_rgb)


def map_targets(fr: dict, model: ObjectModel, center, side: float, n: int) -> dict:
    """The n x n targets of one crop (maps nearest): mask (visible), valid (mask & the matte's valid), flow
    (output-map pixels: full-image px times s = n / side), rho, xyz (normalised by the model box), has_xyz and
    the region labels (the frame's own when it has them: a pack's, computed from float32 xyz)."""
    M = crop_matrix(center, side, n)
    mask = warp(fr["mask"].astype(np.uint8), M, n, nearest=True) > 0
    xyz = warp(fr["xyz"].astype(np.float32), M, n, nearest=True)
    has_xyz = mask & (np.abs(xyz).sum(-1) > 0)
    if "regions" in fr:
        regions = np.where(has_xyz, warp(fr["regions"], M, n, nearest=True), 0).astype(np.int64)
    else:
        regions = region_labels(xyz, has_xyz, model.fps)
    return {
        "mask": mask, "valid": (warp(fr["valid"].astype(np.uint8), M, n, nearest=True) > 0) & mask,
        "flow": crop_flow(fr["flow"], M, n), "rho": warp(fr["rho"], M, n, nearest=True, border=1.0),
        "xyz": np.where(has_xyz[..., None], (xyz - model.xyz_min) / model.xyz_size, 0.0), "has_xyz": has_xyz,
        "regions": regions,
    }


def crop_for_inference(rgb_u8: np.ndarray, bbox, input_res: int, pad_scale: float,
                       normalisation=(IMAGENET_MEAN, IMAGENET_STD), window=None):
    """Test-time crop of an RGB uint8 image: (CHW float32 image normalised by the backbone's (mean, std), centre,
    side, box_wh), centre and side in image pixels. `window` ((W, H), frame_scale, frame_offset): rgb_u8 is a
    window of a W x H image (a pack's test crop, CropRecord's frame convention)."""
    mean, std = (np.asarray(v, np.float32) for v in normalisation)
    (W, H), scale, offset = window or (rgb_u8.shape[1::-1], 1.0, np.zeros(2))
    center, side = dzi_crop(bbox, (W, H), pad_scale)
    M = crop_matrix(scale * center + np.asarray(offset), scale * side, input_res)
    img = warp(io.to_unit_float(rgb_u8), M, input_res, nearest=False)
    img = ((img - mean) / std).transpose(2, 0, 1)
    box_wh = np.array([max(bbox[2], 1.0), max(bbox[3], 1.0)])
    return np.ascontiguousarray(img, np.float32), center, side, box_wh
