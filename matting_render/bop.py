"""The one BOP reader and writer (bop_toolkit's `inout` is the model): scene JSONs, models, models_info, split
walking into typed instance records, and the dataset's files of one instance (RGB, depth, masks, matte, xyz).

Every stage reads a dataset through this module; no other module opens a scene JSON. Layout and conventions:
../shared/CONVENTIONS.md and docs/FORMATS.md. JSON keys are strings of ints on disk and ints in memory.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import io
from .bop_checks import check_K, check_R, check_t
from .errors import InputError
from .maps import BY_NAME as MAPS_BY_NAME
from .maps import RENDERED
from .matte.files import Matte, read_matte_exrs

DEPTH_SCALE = 0.1          # mm per depth PNG unit of the datasets this project writes (docs/FORMATS.md)
SCENE_JSONS = ("scene_gt", "scene_gt_info", "scene_camera", "scene_rfa")
MAP_DIRS = tuple(m.name for m in RENDERED)   # the folders `render` writes (maps.MAPS)
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")
SPLIT_ORDER = ("train_pbr", "train", "val", "test")   # known splits in data-flow order, others after


# ----------------------------------------------------------------------------------------------- paths
def scene_path(root, split: str, scene_id: int) -> Path:
    return Path(root) / split / f"{int(scene_id):06d}"


def instance_stem(im_id: int, gt_index: int) -> str:
    return f"{int(im_id):06d}_{int(gt_index):06d}"


def map_path(scene_dir, kind: str, im_id: int, gt_index: int | None = None) -> Path:
    """File of one image (gt_index None: rgb/, depth/) or of one instance (mask/, flow/, ...) in a scene folder."""
    ext = MAPS_BY_NAME[kind].suffix if kind in MAPS_BY_NAME else ".png"
    stem = f"{int(im_id):06d}" if gt_index is None else instance_stem(im_id, gt_index)
    return Path(scene_dir) / kind / f"{stem}{ext}"


def image_path(scene_dir, kind: str, im_id: int) -> Path:
    """rgb/ or depth/ image of `im_id` in whichever of BOP's extensions exists (.png when none does)."""
    for ext in IMAGE_EXTS:
        p = Path(scene_dir) / kind / f"{int(im_id):06d}{ext}"
        if p.is_file():
            return p
    return map_path(scene_dir, kind, im_id)


def scene_json_path(scene_dir, name: str) -> Path:
    """One of a scene folder's JSONs (name: scene_gt, scene_gt_info, scene_camera, scene_rfa)."""
    return Path(scene_dir) / f"{name}.json"


def model_path(root, obj_id: int) -> Path:
    return Path(root) / "models" / f"obj_{int(obj_id):06d}.ply"


def models_info_path(root) -> Path:
    return Path(root) / "models" / "models_info.json"


def objects_yaml_path(root) -> Path:
    return Path(root) / "models" / "objects.yaml"


# ----------------------------------------------------------------------------------------------- JSON
def read_int_keyed(path) -> dict:
    """A scene JSON (or models_info.json) with its string-of-int keys turned into ints."""
    data = io.read_json(path)
    if not isinstance(data, dict):
        raise InputError(path, "expected a JSON object keyed by image id")
    try:
        return {int(k): v for k, v in data.items()}
    except ValueError:
        raise InputError(path, "keys must be integers (image or object ids)") from None


def require(entry: dict, key: str, path, where: str = ""):
    """entry[key], or an InputError naming the file and the entry that lacks it."""
    if not isinstance(entry, dict) or key not in entry:
        raise InputError(path, f"{where + ': ' if where else ''}missing field {key!r}")
    return entry[key]


def read_camera(root) -> dict:
    """camera.json of the dataset ({} when absent: per-image intrinsics are in scene_camera.json)."""
    p = Path(root) / "camera.json"
    return io.read_json(p) if p.is_file() else {}


def write_camera(root, camera: dict) -> None:
    io.write_json(Path(root) / "camera.json", camera)


def camera_json(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                depth_scale: float = DEPTH_SCALE) -> dict:
    return {"cx": cx, "cy": cy, "depth_scale": depth_scale, "fx": fx, "fy": fy, "height": height, "width": width}


def write_scene_jsons(scene_dir, records: dict[int, dict]) -> None:
    """scene_gt / scene_gt_info / scene_camera / scene_rfa .json of one scene from per-image records
    ({im_id: {"scene_gt": [...], "scene_gt_info": [...], "scene_camera": {...}, "scene_rfa": [...]}}), atomically."""
    for name in SCENE_JSONS:
        write_scene_json(scene_dir, name, {i: r[name] for i, r in records.items()})


def write_scene_json(scene_dir, name: str, per_image: dict[int, object]) -> None:
    """One scene JSON (name: scene_gt, scene_gt_info, scene_camera, scene_rfa) from {im_id: entry}, keys sorted,
    atomically."""
    io.write_json(scene_json_path(scene_dir, name), {str(i): per_image[i] for i in sorted(per_image)})


# ----------------------------------------------------------------------------------------------- targets
TARGETS_FILE = "test_targets_bop19.json"
TARGET_MIN_VISIB = 0.1     # BOP19: a GT instance is a target when at least this visible


def derive_targets(scene_id: int, gt: dict, gt_info: dict, min_visib: float = TARGET_MIN_VISIB) -> list[dict]:
    """BOP19 targets of one scene as BOP derives them: per image and object, the instances with visib_fract >=
    min_visib (1 when scene_gt_info has no entry). Keys sorted as BOP writes them."""
    out = []
    for im_id in sorted(gt):
        infos = gt_info.get(im_id, [])
        ids = [g["obj_id"] for k, g in enumerate(gt[im_id])
               if (infos[k].get("visib_fract", 1.0) if k < len(infos) else 1.0) >= min_visib]
        out += [{"im_id": int(im_id), "inst_count": ids.count(o), "obj_id": int(o), "scene_id": int(scene_id)}
                for o in sorted(set(ids))]
    return out


def read_targets(root, filename: str = TARGETS_FILE) -> list[dict] | None:
    """The targets file of the dataset (list of {scene_id, im_id, obj_id, inst_count}), None when absent."""
    p = Path(root) / filename
    if not p.is_file():
        return None
    data = io.read_json(p)
    if not isinstance(data, list):
        raise InputError(p, "expected a list of {scene_id, im_id, obj_id, inst_count}")
    for i, t in enumerate(data):
        for key in ("scene_id", "im_id", "obj_id", "inst_count"):
            require(t, key, p, f"target {i}")
    return data


def write_targets(root, targets: list[dict], filename: str = TARGETS_FILE) -> None:
    io.write_json(Path(root) / filename, targets)


# ----------------------------------------------------------------------------------------------- models
def read_models_info(root) -> dict[int, dict]:
    return read_int_keyed(models_info_path(root))


def model_info(infos: dict[int, dict], obj_id: int, root) -> dict:
    """The models_info entry of `obj_id`, or an InputError naming models_info.json."""
    if int(obj_id) not in infos:
        raise InputError(models_info_path(root), f"no entry for obj_id {obj_id}")
    return infos[int(obj_id)]


def write_models(root, meshes: dict, infos: dict[int, dict], objects: dict[int, dict]) -> None:
    """models/obj_XXXXXX.ply (binary, with vertex normals), models_info.json and objects.yaml, atomically."""
    import yaml
    from trimesh.exchange.ply import export_ply

    for obj_id, mesh in meshes.items():
        with io.atomic_target(model_path(root, obj_id)) as tmp:
            tmp.write_bytes(export_ply(mesh, encoding="binary", vertex_normal=True))
    io.write_json(models_info_path(root), {str(k): v for k, v in infos.items()})
    with io.atomic_target(objects_yaml_path(root)) as tmp:
        tmp.write_text(yaml.safe_dump(objects, sort_keys=True))


def read_model(root, obj_id: int):
    """The model mesh of `obj_id` (trimesh, mm, vertex order as in the file)."""
    return io.read_mesh(model_path(root, obj_id))


def read_model_and_info(root, infos: dict[int, dict], obj_id: int) -> tuple[dict, object]:
    """(models_info entry, mesh) of `obj_id`, the entry checked against the mesh (bop_checks.check_model_info)."""
    from .bop_checks import check_model_info

    mesh = read_model(root, obj_id)
    return check_model_info(model_info(infos, obj_id, root), mesh, models_info_path(root), obj_id), mesh


def _objects_yaml(root) -> tuple[Path, dict]:
    """(path, content) of models/objects.yaml ({obj_id: {name, source, ior}}, as `render` writes it); {} without."""
    p = objects_yaml_path(root)
    data = (io.read_yaml(p) or {}) if p.is_file() else {}
    if not isinstance(data, dict):
        raise InputError(p, "expected a mapping obj_id -> {name, source, ior}")
    return p, data


def object_names(root) -> dict[int, str]:
    """obj_id -> name from models/objects.yaml ({obj_id: {name, source, ior}}, as `render` writes it); {} without."""
    p, data = _objects_yaml(root)
    names = {}
    for k, v in data.items():
        try:
            names[int(k)] = str(v["name"] if isinstance(v, dict) else v)
        except (KeyError, TypeError, ValueError):
            raise InputError(p, f"entry {k!r}: expected obj_id: {{name: ...}}") from None
    return names


def resolve_object(spec, obj_ids, names: dict[int, str], where) -> int:
    """One --obj value (an id, 'obj_000003' or a name of models/objects.yaml) -> one of `obj_ids`; anything else
    is an InputError at `where` listing what is there."""
    s = str(spec).strip()
    digits = s[4:] if s.startswith("obj_") else s
    oid = int(digits) if digits.isdigit() else {v: k for k, v in names.items()}.get(s)
    if oid not in obj_ids:
        known = ", ".join(f"{o} ({names[o]})" if o in names else str(o) for o in sorted(obj_ids))
        raise InputError(where, f"unknown object {s!r}: there are {known}")
    return int(oid)


def object_iors(root) -> dict[int, float]:
    """obj_id -> ior from models/objects.yaml, for the objects that give one number ({} without the file; a
    [min, max] range, which render drew per instance into scene_rfa.json, gives none)."""
    p, data = _objects_yaml(root)
    out = {}
    for k, v in data.items():
        if isinstance(v, dict) and v.get("ior") is not None and not isinstance(v["ior"], list):   # a list: a range
            try:
                out[int(k)] = float(v["ior"])
            except (TypeError, ValueError):
                raise InputError(p, f"entry {k!r}: ior must be a number, got {v['ior']!r}") from None
    return out


def resolve_obj_ids(root, specs) -> list[int]:
    """Object specs (ids, 'obj_000003', or names from models/objects.yaml) -> sorted obj ids; empty: every model."""
    all_ids = sorted(read_models_info(root))
    names = object_names(root)
    return sorted({resolve_object(s, all_ids, names, models_info_path(root)) for s in specs}) or all_ids


# ----------------------------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class Scene:
    """One scene folder's JSONs, keyed by image id (gt_info and rfa are {} when their file is absent)."""

    split: str
    scene_id: int
    dir: Path
    gt: dict
    camera: dict
    gt_info: dict = field(default_factory=dict)
    rfa: dict = field(default_factory=dict)

    def json_path(self, name: str) -> Path:
        return scene_json_path(self.dir, name)

    def K(self, im_id: int) -> np.ndarray:
        cam = require(self.camera, im_id, self.dir / "scene_camera.json")
        path = self.dir / "scene_camera.json"
        return check_K(require(cam, "cam_K", path, f"image {im_id}"), path, f"image {im_id}")


def splits(root) -> list[str]:
    """Split folders of the dataset that hold at least one scene folder, in data-flow order."""
    root = Path(root)
    found = [p.name for p in root.iterdir() if p.is_dir() and scene_dirs(p)] if root.is_dir() else []
    return sorted(found, key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s))


def scene_dirs(split_dir) -> list[Path]:
    """Scene folders (digit names holding scene_gt.json) of a split folder, sorted."""
    split_dir = Path(split_dir)
    return sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()
                  and (p / "scene_gt.json").is_file()) if split_dir.is_dir() else []


def read_scene(scene_dir, split: str = "") -> Scene:
    d = Path(scene_dir)
    optional = {name: read_int_keyed(d / f"{name}.json") if (d / f"{name}.json").is_file() else {}
                for name in ("scene_gt_info", "scene_rfa")}
    return Scene(split or d.parent.name, int(d.name), d, read_int_keyed(d / "scene_gt.json"),
                 read_int_keyed(d / "scene_camera.json"), optional["scene_gt_info"], optional["scene_rfa"])


def read_split(root, split: str) -> dict[int, Scene]:
    """scene_id -> Scene for every scene folder of DATASET/split; a missing or empty split is an InputError."""
    split_dir = Path(root) / split
    if not split_dir.is_dir():
        raise InputError(split_dir, "split folder not found")
    scenes = {int(d.name): read_scene(d, split) for d in scene_dirs(split_dir)}
    if not scenes:
        raise InputError(split_dir, "no scene folders (000000/scene_gt.json, ...) found")
    return scenes


# ----------------------------------------------------------------------------------------------- instances
@dataclass(frozen=True)
class Instance:
    """One GT instance: where it is (split, scene, image, index in scene_gt), what (obj_id, pose, camera, image
    size), and its scene_gt_info / scene_rfa entries ({} when the dataset has none)."""

    split: str
    scene_id: int
    im_id: int
    gt_index: int
    obj_id: int
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray                 # mm
    width: int
    height: int
    scene_dir: Path
    info: dict
    rfa: dict
    depth_scale: float

    @property
    def name(self) -> str:
        return f"{self.split}/{self.scene_id:06d}/{self.stem}"

    @property
    def keeps_rgb(self) -> bool:
        """The image's RGB is kept as rendered (scene_rfa names its scene kind, e.g. tabletop); without the key it
        shows the objects in front of a screen image that a loader may replace through the matte."""
        return "scene" in self.rfa

    @property
    def stem(self) -> str:
        return instance_stem(self.im_id, self.gt_index)

    def json_path(self, name: str) -> Path:
        """Its scene's JSON `name` (scene_gt, scene_gt_info, scene_camera, scene_rfa), e.g. to name in errors."""
        return scene_json_path(self.scene_dir, name)

    def path(self, kind: str) -> Path:
        """This instance's file of `kind` (maps.MAPS: mask, flow, ...) or its image's (rgb, depth)."""
        if kind in MAPS_BY_NAME and not MAPS_BY_NAME[kind].per_instance:
            return image_path(self.scene_dir, kind, self.im_id)
        return map_path(self.scene_dir, kind, self.im_id, self.gt_index)

    @property
    def visib_fract(self) -> float:
        return float(self.info.get("visib_fract", 1.0))


def depth_scale(scene: Scene, im_id: int, camera: dict) -> float:
    """mm per depth PNG unit of an image: its scene_camera.json depth_scale, else camera.json's (`camera`,
    read_camera), else 1."""
    return float(scene.camera[im_id].get("depth_scale", camera.get("depth_scale", 1.0)))


def image_size(root, scene: Scene) -> tuple[int, int]:
    """(width, height) from camera.json, else from the scene's first RGB image."""
    cam = read_camera(root)
    if cam.get("width") and cam.get("height"):
        return int(cam["width"]), int(cam["height"])
    first = min(scene.gt) if scene.gt else 0
    h, w = io.read_image(image_path(scene.dir, "rgb", first)).shape[:2]
    return w, h


def scene_instances(root, scene: Scene, obj_ids=None, images: int | None = None) -> list[Instance]:
    """The GT instances of one scene (of `obj_ids` when given; of the first `images` images when given)."""
    width, height = image_size(root, scene)
    camera = read_camera(root)
    gt_path, rfa_path = scene.dir / "scene_gt.json", scene.dir / "scene_rfa.json"
    out = []
    for im_id in sorted(scene.gt)[:images]:
        gts, K = scene.gt[im_id], scene.K(im_id)
        infos, rfas = scene.gt_info.get(im_id, []), scene.rfa.get(im_id, [])
        if scene.rfa and len(rfas) != len(gts):
            raise InputError(rfa_path, f"image {im_id}: {len(rfas)} entries, scene_gt.json has {len(gts)}")
        scale = depth_scale(scene, im_id, camera)
        for k, g in enumerate(gts):
            where = f"image {im_id} instance {k}"
            obj_id = int(require(g, "obj_id", gt_path, where))
            if obj_ids is not None and obj_id not in obj_ids:
                continue
            rfa = rfas[k] if k < len(rfas) else {}
            if int(rfa.get("obj_id", obj_id)) != obj_id:
                raise InputError(rfa_path, f"{where}: obj_id {rfa.get('obj_id')} but scene_gt.json says {obj_id}")
            out.append(Instance(
                scene.split, scene.scene_id, im_id, k, obj_id, K,
                check_R(require(g, "cam_R_m2c", gt_path, where), gt_path, where),
                check_t(require(g, "cam_t_m2c", gt_path, where), gt_path, where),
                width, height, scene.dir, infos[k] if k < len(infos) else {}, rfa, scale))
    return out


def instances(root, split: str | None = None, obj_ids=None, min_visib: float | None = None,
              images: int | None = None) -> list[Instance]:
    """Every GT instance of one split (None: every split), of `obj_ids` (None: all), with visib_fract >= min_visib
    (None: all), of the first `images` images of each split (None: all). May be empty."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset folder not found")
    out = []
    for sp in [split] if split else splits(root):
        left = images
        for scene in read_split(root, sp).values():
            out += scene_instances(root, scene, obj_ids, left)
            if left is not None:
                left -= min(left, len(scene.gt))
                if left == 0:
                    break
    if min_visib is not None:
        out = [i for i in out if i.visib_fract >= min_visib]
    return out


# ----------------------------------------------------------------------------------------------- files
def read_mask(path) -> np.ndarray:
    """A BOP mask PNG (0 / 255, or 0 / 65535) as bool: the one mask rule, above half of full scale."""
    img = io.read_image(path, rgb=False)
    if img.ndim == 3:
        img = img[..., 0]
    return io.to_unit_float(img) > 0.5


def read_instance_mask(inst: Instance, kind: str = "mask") -> np.ndarray:
    """The instance's mask/ (or mask_visib/) as bool, of the image's size."""
    return _checked(inst, inst.path(kind), read_mask(inst.path(kind)))


def read_rgb(inst: Instance) -> np.ndarray:
    """The instance's image as HxWx3 (grey images repeated), dtype as stored."""
    img = _checked(inst, inst.path("rgb"), io.read_image(inst.path("rgb")))
    return np.repeat(img[..., None], 3, -1) if img.ndim == 2 else img[..., :3]


def read_xyz(inst: Instance) -> np.ndarray:
    """Model coordinates (H, W, 3) mm of the first surface hit; 0 outside the object."""
    ch = io.read_exr(inst.path("xyz"))
    if not {"R", "G", "B"} <= set(ch):
        raise InputError(inst.path("xyz"), f"xyz EXR lacks R, G, B (found {sorted(ch)})")
    return _checked(inst, inst.path("xyz"), np.stack([ch["R"], ch["G"], ch["B"]], -1))


def read_depth_mm(inst: Instance) -> np.ndarray:
    raw = io.read_image(inst.path("depth"), rgb=False).astype(np.float64)
    return _checked(inst, inst.path("depth"), raw * inst.depth_scale)


def read_matte(inst: Instance) -> Matte:
    """The instance's matte (flow px, valid, rho, amodal mask), sizes checked against the image."""
    m = read_matte_exrs(inst.path("flow"), inst.path("rho"), read_mask(inst.path("mask")))
    for kind, a in (("flow", m.flow), ("rho", m.rho), ("mask", m.mask)):
        _checked(inst, inst.path(kind), a)
    return m


def _checked(inst: Instance, path, a: np.ndarray) -> np.ndarray:
    if a.shape[:2] != (inst.height, inst.width):
        raise InputError(path, f"size {a.shape[1]}x{a.shape[0]} differs from the image's {inst.width}x{inst.height}")
    return a
