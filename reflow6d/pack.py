"""`reflow6d pack`: a dataset's training and test crops in one compressed file that `train` and `evaluate` read as
they read the folder, on a machine with torch, numpy and OpenCV only (no Blender, trimesh, scipy, YAML: the
learner machine of docs/MODEL.md).

What is stored per training instance is a *window* of its frame (RGB, visible mask, matte valid, flow, rho, xyz,
region labels) large enough for every Dynamic Zoom-In crop the config can draw, so the jitter, the background
replacement through the matte and the colour sequence run on it unchanged (reflow6d.data.CropDataset). A window
keeps the image's own pixels where the crop enlarges them (side <= input_res: the crops are then those of the
folder, the maps to float16); where the crop shrinks the image, the window is resampled on the unjittered crop's
pixel grid (an unjittered crop is then a slice of it; jittered ones are resampled twice, and the matte is stored
at that grid's resolution). Per test target: the window of its test-time crop (GT visible box) and, per target
image, its GT, camera and depth for the BOP scores. Per object: surface samples, region centres, box, mesh,
models_info and the symmetry transformations (precomputed: sampling a continuous symmetry needs scipy).

File: a numpy .npz (`np.load(FILE)`, no pickles): "format" (FORMAT), "meta" (JSON bytes) and the arrays named
below; variable-size windows are concatenated, records say where each one starts.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matting_render.errors import InputError

from .config import Config
from .data import CropDataset, CropRecord, ObjectModel, dzi_crop, region_labels, warp

FORMAT = "reflow6d-pack/1"
MARGIN = 2          # window pixels beyond the farthest crop pixel: bilinear lookups and rounding stay inside
JPEG_QUALITY = 95
# config keys whose value shaped what was packed: training from the pack must use the same (dzi_*: at most)
PACK_KEYS = (("data", "split"), ("data", "input_res"), ("data", "pad_scale"), ("data", "bbox_type"),
             ("data", "min_visib"), ("data", "n_model_points"), ("model", "n_regions"))
AT_MOST_KEYS = (("data", "dzi_scale"), ("data", "dzi_shift"))
REQUIRED = ("train_records", "train_rgb", "train_rgb_ends", "train_bits", "train_flow", "train_rho", "train_xyz",
            "train_regions")
OBJECT_ARRAYS = ("points", "fps", "xyz_min", "xyz_size", "vertices", "faces")
# record columns: obj_id, R (9), t (3), K (9), box (4), W, H, screen, frame_scale, frame_offset (2), window h, w
_COLS = {"obj_id": 1, "R": 9, "t": 3, "K": 9, "box": 4, "wh": 2, "screen": 1, "scale": 1, "offset": 2, "shape": 2}
_SLICES, _n = {}, 0
for _k, _w in _COLS.items():
    _SLICES[_k], _n = slice(_n, _n + _w), _n + _w
N_COLS = _n


# ------------------------------------------------------------------------------------------------ windows
def window_geometry(box, image_wh, input_res: int, pad_scale: float, dzi_scale: float = 0.0,
                    dzi_shift: float = 0.0) -> tuple[float, np.ndarray, tuple[int, int]]:
    """(frame_scale, frame_offset, (w, h)) of the window that holds every crop of `box` with jitter up to
    dzi_scale / dzi_shift (0: the test-time crop). frame pixel = frame_scale * image pixel + frame_offset."""
    W, H = image_wh
    center, side = dzi_crop(box, (W, H), pad_scale)
    reach = side * (1 + dzi_scale) / 2 + dzi_shift * np.asarray(box[2:4], np.float64)   # per axis, image px
    scale = min(1.0, input_res / side)
    if scale == 1.0:     # the image's own pixels, cut at integers and to the image
        lo = np.clip(np.floor(center - reach) - MARGIN, 0, [W, H])
        hi = np.clip(np.ceil(center + reach) + MARGIN + 1, 0, [W, H])
        return 1.0, -lo, (int(hi[0] - lo[0]), int(hi[1] - lo[1]))
    # the unjittered crop's grid (pixel (N - 1) / 2 at the centre), m crop pixels wider on each side
    m = np.ceil(scale * reach - input_res / 2).clip(0) + MARGIN
    offset = (input_res - 1) / 2 - scale * center + m
    return scale, offset, (int(input_res + 2 * m[0]), int(input_res + 2 * m[1]))


def cut_window(frame: dict, scale: float, offset, size) -> dict:
    """The window of a full-image frame (reflow6d.data's keys; rgb uint8 here): an integer cut at scale 1, else
    a resampling (RGB bilinear, maps nearest, flow vectors times scale); region labels are added by the caller."""
    if scale == 1.0:
        x0, y0 = (int(round(-v)) for v in offset)
        return {k: v[y0:y0 + size[1], x0:x0 + size[0]] for k, v in frame.items()}
    A = np.array([[scale, 0.0, offset[0]], [0.0, scale, offset[1]]])
    out = {"rgb": np.round(warp(frame["rgb"].astype(np.float32), A, size, nearest=False)).astype(np.uint8)}
    for k in ("mask", "valid"):
        if k in frame:
            out[k] = warp(frame[k].astype(np.uint8), A, size, nearest=True) > 0
    if "flow" in frame:
        out["flow"] = warp(frame["flow"].astype(np.float32), A, size, nearest=True) * np.float32(scale)
        out["rho"] = warp(frame["rho"].astype(np.float32), A, size, nearest=True, border=1.0)
        out["xyz"] = warp(frame["xyz"].astype(np.float32), A, size, nearest=True)
    return out


def encode_rgb(rgb_u8: np.ndarray, codec: str) -> bytes:
    ext, params = (".png", []) if codec == "png" else (".jpg", [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb_u8[..., ::-1]), params)
    if not ok:
        raise ValueError(f"cv2.imencode {ext} failed")
    return buf.tobytes()


def decode_rgb(data: np.ndarray) -> np.ndarray:
    return cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1]


def record_row(rec: CropRecord, shape) -> np.ndarray:
    row = np.zeros(N_COLS)
    vals = {"obj_id": rec.obj_id, "R": rec.R, "t": rec.t, "K": rec.K, "box": rec.bbox, "wh": rec.image_wh,
            "screen": float(rec.screen), "scale": rec.frame_scale, "offset": rec.frame_offset, "shape": shape}
    for k, v in vals.items():
        row[_SLICES[k]] = np.ravel(np.asarray(v, np.float64))
    return row


def row_record(row: np.ndarray) -> tuple[CropRecord, tuple[int, int]]:
    """(record, window (h, w)) of a records row."""
    g = {k: row[s] for k, s in _SLICES.items()}
    rec = CropRecord(int(g["obj_id"][0]), g["R"].reshape(3, 3), g["t"].copy(), g["K"].reshape(3, 3), g["box"].copy(),
                     (int(g["wh"][0]), int(g["wh"][1])), bool(g["screen"][0]), float(g["scale"][0]),
                     g["offset"].copy())
    return rec, (int(g["shape"][0]), int(g["shape"][1]))


# ------------------------------------------------------------------------------------------------ reading
def ends_of(lengths) -> np.ndarray:
    """Where each of consecutive pieces of these lengths ends in their concatenation."""
    return np.cumsum(np.asarray(lengths, np.int64))


def piece(flat: np.ndarray, ends: np.ndarray, i: int) -> np.ndarray:
    """The i-th piece of a concatenation (ends: ends_of their lengths)."""
    return flat[(ends[i - 1] if i else 0):ends[i]]


def _int_keys(d: dict) -> dict:
    return {int(k): v for k, v in d.items()}


@dataclass
class Pack:
    """A pack file read whole into memory (arrays by name, meta the JSON header)."""
    path: Path
    arrays: dict
    meta: dict

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.arrays:
            raise InputError(self.path, f"no array {key!r}: truncated, or not written by `reflow6d pack`")
        return self.arrays[key]

    @property
    def obj_ids(self) -> list[int]:
        return [int(o) for o in self.meta["obj_ids"]]

    @property
    def names(self) -> dict[int, str]:
        """obj_id -> name (the dataset's models/objects.yaml)."""
        return _int_keys(self.meta["objects"]["obj_names"])

    @property
    def models_info(self) -> dict[int, dict]:
        """obj_id -> the dataset's models_info.json entry, as read."""
        return _int_keys(self.meta["objects"]["models_info"])

    def resolve_obj_ids(self, specs) -> list[int]:
        """Object specs (ids, 'obj_000003', names) -> sorted obj ids of the pack; empty: all of them."""
        from matting_render.bop import resolve_object

        return sorted({resolve_object(s, self.obj_ids, self.names, self.path) for s in specs}) or self.obj_ids

    def objects_record(self, obj_ids) -> dict:
        """reflow6d.checkpoint.checkpoint_objects of the packed dataset for `obj_ids`."""
        from .checkpoint import objects_record

        return objects_record(self.models_info, self.names, obj_ids)

    def object_model(self, oid: int) -> ObjectModel:
        j = self.obj_ids.index(oid)
        syms = {float(step): [{"R": R, "t": t.reshape(3, 1)} for R, t in zip(self[f"obj{j}_sym{k}_R"],
                                                                              self[f"obj{j}_sym{k}_t"])]
                for k, step in enumerate(self.meta["sym_steps"])}
        return ObjectModel(oid, self[f"obj{j}_points"], self[f"obj{j}_fps"], self.models_info[oid],
                           self[f"obj{j}_xyz_min"], self[f"obj{j}_xyz_size"], syms)

    def mesh(self, oid: int) -> tuple[np.ndarray, np.ndarray]:
        j = self.obj_ids.index(oid)
        return self[f"obj{j}_vertices"].astype(np.float64), self[f"obj{j}_faces"].astype(np.int64)

    def check_config(self, cfg: Config, source="config") -> None:
        """Refuse a config whose pack-bound keys differ from those the pack was made with (one line each)."""
        made = self.meta["config"]
        for sec, key in PACK_KEYS + AT_MOST_KEYS:
            want, have = getattr(getattr(cfg, sec), key), made[sec][key]
            if want != have and not ((sec, key) in AT_MOST_KEYS and want <= have):
                limit = "at most " if (sec, key) in AT_MOST_KEYS else ""
                raise InputError(self.path, f"{sec}.{key}: packed with {have!r}, {source} asks {want!r} (needs "
                                            f"{limit}{have!r}; re-pack with --set {sec}.{key}={want})")
        if cfg.loss.max_sym_disc_step not in self.meta["sym_steps"]:
            raise InputError(self.path, f"loss.max_sym_disc_step: the pack holds symmetries sampled at "
                                        f"{self.meta['sym_steps']}, {source} asks {cfg.loss.max_sym_disc_step}")


def is_pack(path) -> bool:
    """A file (a dataset is a folder): `train` / `evaluate` then read it as a pack."""
    return Path(path).is_file()


def read_pack(path) -> Pack:
    """The whole pack in memory, or one InputError line naming the file (not a pack, another format version,
    damaged)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 -- a foreign, truncated or damaged file: zip, zlib, npy header errors
        raise InputError(path, f"not a reflow6d pack (cannot read it as .npz: {type(e).__name__})") from None
    fmt = str(arrays["format"]) if "format" in arrays else None
    if fmt != FORMAT:
        raise InputError(path, f"not a {FORMAT} file (format {fmt!r}): write it with this version's "
                               "`reflow6d pack`" if fmt else "not a reflow6d pack (no 'format' array)")
    pack = Pack(path, arrays, {})
    try:
        pack.meta = json.loads(pack["meta"].tobytes().decode())
        missing = [k for k in ("config", "obj_ids", "objects", "sym_steps", "train", "test") if k not in pack.meta]
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(path, f"damaged meta ({type(e).__name__})") from None
    if missing:
        raise InputError(path, f"meta lacks {', '.join(missing)}: not written by `reflow6d pack`")
    for key in REQUIRED + tuple(f"obj{j}_{k}" for j in range(len(pack.obj_ids)) for k in OBJECT_ARRAYS):
        pack[key]  # noqa: B018 -- one line naming the first missing array
    return pack


class PackedDataset(CropDataset):
    """BOPMatteDataset's samples from a pack's training windows (the same __getitem__)."""

    def __init__(self, pack: Pack, obj_ids, cfg, normalisation):
        """`cfg`: the run's DataConfig (its pack-bound keys checked by Pack.check_config)."""
        from matting_render.backgrounds import BackgroundSource

        from .data import BackgroundBank

        self.pack, self.cfg, self.obj_ids = pack, cfg, list(obj_ids)
        self.mean, self.std = (np.asarray(v, np.float32) for v in normalisation)
        self.models = {o: pack.object_model(o) for o in self.obj_ids}
        rows = pack["train_records"]
        self.rows = [i for i in range(len(rows)) if int(rows[i, 0]) in self.obj_ids]
        if not self.rows:
            raise InputError(pack.path, f"no training instances of objects {self.obj_ids}")
        self.backgrounds = BackgroundBank(BackgroundSource(cfg.bg_folder or None), cfg.bg_bank)
        self._frames: dict[int, dict] = {}
        self._pixel_ends = ends_of(rows[:, _SLICES["shape"]].prod(1))

    def __len__(self):
        return len(self.rows)

    def record(self, i: int, frame: dict) -> CropRecord:
        return row_record(self.pack["train_records"][self.rows[i]])[0]

    def load_frame(self, i: int) -> dict:
        """The i-th training window, decoded (kept decoded with data.cache: a few hundred KB per instance)."""
        if i in self._frames:
            return self._frames[i]
        fr = self._decode_frame(i)
        if self.cfg.cache:
            self._frames[i] = fr
        return fr

    def _decode_frame(self, i: int) -> dict:
        from matting_render.io import to_unit_float

        p, j = self.pack, self.rows[i]
        h, w = row_record(p["train_records"][j])[1]
        px = lambda name, c: piece(p[name], self._pixel_ends * c, j).reshape(h, w, c)  # noqa: E731
        bits = px("train_bits", 1)[..., 0]
        f32 = lambda a: a.astype(np.float32)  # noqa: E731
        return {"rgb": to_unit_float(decode_rgb(piece(p["train_rgb"], p["train_rgb_ends"], j))),
                "mask": (bits & 1) > 0, "valid": (bits & 2) > 0, "flow": f32(px("train_flow", 2)),
                "rho": f32(px("train_rho", 1)[..., 0]), "xyz": f32(px("train_xyz", 3)),
                "regions": px("train_regions", 1)[..., 0]}


# ------------------------------------------------------------------------------------------------ test crops
def test_depth(pack: Pack, k: int) -> np.ndarray | None:
    """Depth (mm) of the pack's k-th test image, None when it had none."""
    ends = pack["test_depth_ends"]
    data = piece(pack["test_depth"], ends, k)
    if not len(data):
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED).astype(np.float64) * pack.meta["test"]["images"][k]["depth_scale"]


def window_regions(win: dict, model: ObjectModel) -> np.ndarray:
    """Region labels (uint8) of a window's pixels that have model coordinates (region_labels at full size)."""
    has = win["mask"] & (np.abs(win["xyz"]).sum(-1) > 0)
    return region_labels(win["xyz"].astype(np.float32), has, model.fps).astype(np.uint8)
