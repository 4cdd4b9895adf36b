"""Typed, validated dataset configs (`configs/*.yaml`), documented key by key in docs/CONFIG.md.

A config is plain YAML read into frozen dataclasses. Every section is checked against its dataclass: an unknown
key, a wrong type or an out-of-range value raises `InputError(config_file, "...")`, which the CLI prints on one
line (exit code 2). Paths (`models_dir`, `backgrounds_dir`, per-object `file`) are resolved relative to the
config file and must exist.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from .config_tree import read_config_file, resolve_config, with_overrides
from .errors import InputError
from .matte.recipe import RHO_ESTIMATORS, MatteRecipe
from .render.normals import CREASE_DEG
from .validation import boolean, check_keys, choice, err, number, number_range, section, string

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
ROTATIONS = ("uniform", "upright")
SPLITS = ("train_pbr", "test")
SCENE_KINDS = ("screen", "tabletop")   # the names of scenes.kinds.KINDS (tested): config does not import the samplers


@dataclass(frozen=True)
class CameraConfig:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> list[list[float]]:
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]


@dataclass(frozen=True)
class ObjectConfig:
    name: str                           # stand-in recipe from the prefix (bottle_1 -> bottle, variant 1)
    file: str | None = None             # CAD file (.obj/.ply); relative names are looked up in models_dir
    ior: float | None = None            # defaults to render.ior
    symmetries_discrete: list = field(default_factory=list)  # 4x4 row-major flattened (16 numbers), mm
    symmetries_continuous: list | None = None  # BOP [{axis, offset mm}]; None: z axis for revolved stand-ins


@dataclass(frozen=True)
class SplitConfig:
    views: int
    seed: int


@dataclass(frozen=True)
class SceneConfig:
    distance_mm: tuple[float, float] = (400.0, 700.0)   # camera z of the object centre
    rotation: str = "uniform"                           # uniform | upright
    elevation_deg: tuple[float, float] = (20.0, 60.0)   # camera pitch above the support plane (upright)
    objects_per_image: tuple[int, int] = (1, 1)         # inclusive range
    distractors: tuple[int, int] = (0, 0)               # opaque boxes/cylinders per image, inclusive range
    min_visible_fraction: float = 0.9                   # of the object's surface points inside the image
    screen_offset_mm: float = 150.0                     # screen this far behind the farthest object surface
    screen_depth_mm: float | None = None                # fixed screen depth instead (camera z, mm)
    max_tries: int = 200                                # pose resamples before giving up on an image
    # kind: screen (objects in front of the calibration screen) | tabletop (docs/SCENES.md: dropped on a table,
    # camera on a shell at distance_mm from the objects' centre and elevation_deg above the table)
    kind: str = "screen"
    table_half_mm: float = 400.0                        # tabletop: the table is 2x this square
    drop_area_mm: float = 120.0                         # tabletop: bodies dropped within +- this of the centre
    roll_deg: tuple[float, float] = (0.0, 0.0)          # tabletop: camera roll about its optical axis
    sky_strength: tuple[float, float] = (0.01, 0.04)    # tabletop: Cycles' physical sky (its sun is bright)
    sun_elevation_deg: tuple[float, float] = (15.0, 75.0)
    area_lights: tuple[int, int] = (1, 2)
    walls: bool = True                                  # tabletop: one-sided walls along the table's edges
    floor: bool = True                                  # tabletop: a floor under the table, to the horizon
    textures: str = "bank"                              # tabletop: bank (package photos and procedural) | plain
    table_textures_dir: str | None = None               # tabletop: photos for the table top (else procedural)
    distractors_dir: str | None = None                  # tabletop: distractor meshes (mm; else boxes, cylinders)
    hdri_dir: str | None = None                         # tabletop: environment maps (.hdr/.exr; else the sky)
    hdri_strength: tuple[float, float] = (0.5, 1.5)


@dataclass(frozen=True)
class RenderConfig:
    ior: float | tuple[float, float] = 1.5    # one IOR, or [min, max]: each glass instance draws its own
    backgrounds: str = "procedural"           # procedural | dir
    backgrounds_dir: str | None = None        # photos (jpg/png) when backgrounds == dir
    rgb_samples: int = 64
    denoise: bool = True
    denoise_quality: str | None = None        # OpenImageDenoise: high (None) | balanced | fast
    matte: MatteRecipe = MatteRecipe()       # the matte's keys (rho_samples ... code_margin), flat in the YAML
    light_count: tuple[int, int] = (1, 3)
    world_strength: tuple[float, float] = (0.2, 1.0)
    crease_deg: float = CREASE_DEG            # shading normals: smooth up to this dihedral angle, split beyond
    # what a real camera does to the RGB only, drawn per image (dataset/sensor.py); the defaults are off
    exposure_ev: tuple[float, float] = (0.0, 0.0)
    white_balance: tuple[float, float] = (0.0, 0.0)   # spread of the per-channel gains 1 +- s
    blur_px: tuple[float, float] = (0.0, 0.0)         # Gaussian sigma
    noise: tuple[float, float] = (0.0, 0.0)           # Gaussian sigma in 8-bit levels / 255
    jpeg_quality: tuple[int, int] | None = None       # through JPEG at a quality drawn here; None: never

    def to_dict(self) -> dict:
        """The `render:` section as the YAML has it: the recipe's keys flat, in place of `matte`."""
        d = dataclasses.asdict(self)
        return {k2: v2 for k, v in d.items() for k2, v2 in (v.items() if k == "matte" else [(k, v)])}


@dataclass(frozen=True)
class DatasetConfig:
    name: str
    camera: CameraConfig
    objects: tuple[ObjectConfig, ...]
    splits: dict[str, SplitConfig]
    scene: SceneConfig
    render: RenderConfig
    models_dir: str | None = None
    model_units: str = "mm"
    path: str = ""                            # the YAML it was read from (for messages)

    def to_dict(self) -> dict:
        return dict(dataclasses.asdict(self), render=self.render.to_dict())

    def with_views(self, views: int) -> DatasetConfig:
        splits = {k: dataclasses.replace(s, views=views) for k, s in self.splits.items()}
        return dataclasses.replace(self, splits=splits)


# ----------------------------------------------------------------------------------------------- parsing
def parse_config(data: dict, path="<config>") -> DatasetConfig:
    """Validate a config dict (as read from YAML) into a DatasetConfig. Raises InputError naming `path`."""
    path = Path(path)
    _check_top_level(path, data)
    camera = _parse_camera(path, data["camera"])
    objects = _parse_objects(path, data["objects"])
    splits = _parse_splits(path, data["splits"])
    scene = _parse_scene(path, data.get("scene"))
    render = _parse_render(path, data.get("render"))
    units = choice(path, "model_units", data.get("model_units", "mm"), tuple(UNITS_TO_MM))
    models_dir = data.get("models_dir")
    if models_dir is not None:
        models_dir = str(_existing_dir(path, models_dir, "models_dir is not a folder"))
    cfg = DatasetConfig(name=data["name"], camera=camera, objects=objects, splits=splits, scene=scene,
                        render=render, models_dir=models_dir, model_units=units, path=str(path))
    return dataclasses.replace(cfg, objects=tuple(_resolve_object(o, cfg, path) for o in cfg.objects))


def _check_top_level(path: Path, data) -> None:
    if not isinstance(data, dict):
        raise InputError(path, "config must be a YAML mapping")
    check_keys(path, "", data, DatasetConfig)
    for key in ("name", "camera", "objects", "splits"):
        if key not in data:
            raise InputError(path, f"missing required key '{key}'")
    if not isinstance(data["name"], str) or not data["name"]:
        raise InputError(path, "name: expected a non-empty string")


def _existing_dir(path: Path, value, problem: str) -> Path:
    """`value` resolved against the config's folder; it must be a folder."""
    d = Path(value)
    d = d if d.is_absolute() else path.parent / d
    if not d.is_dir():
        raise InputError(d, problem)
    return d.resolve()


def _parse_camera(P: Path, data) -> CameraConfig:
    return section(P, "camera", data, CameraConfig, {
        "width": lambda w, v: number(P, w, v, int, 1), "height": lambda w, v: number(P, w, v, int, 1),
        "fx": lambda w, v: number(P, w, v, float, 0, lo_open=True),
        "fy": lambda w, v: number(P, w, v, float, 0, lo_open=True),
        "cx": lambda w, v: number(P, w, v), "cy": lambda w, v: number(P, w, v)})


def _parse_objects(P: Path, objs_raw) -> tuple[ObjectConfig, ...]:
    if not isinstance(objs_raw, list) or not objs_raw:
        raise InputError(P, "objects: expected a non-empty list of names or mappings")
    objects = []
    for i, o in enumerate(objs_raw):
        where = f"objects[{i}]"
        oc = section(P, where, {"name": o} if isinstance(o, str) else o, ObjectConfig, {
            "ior": lambda w, v: number(P, w, v, float, 1.0),
            "symmetries_discrete": lambda w, v: _symmetries(P, w, v),
            "symmetries_continuous": lambda w, v: _continuous_symmetries(P, w, v)})
        if not isinstance(oc.name, str) or not oc.name.replace("_", "").isalnum():
            raise InputError(P, f"{where}.name: expected a name like bottle_0, got {oc.name!r}")
        objects.append(oc)
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise InputError(P, "objects: duplicate names")
    return tuple(objects)


def _parse_splits(P: Path, splits_raw) -> dict[str, SplitConfig]:
    if not isinstance(splits_raw, dict) or not splits_raw:
        raise InputError(P, "splits: expected a mapping split -> {views, seed}")
    splits = {}
    for k, v in splits_raw.items():
        if k not in SPLITS:
            raise InputError(P, f"splits: unknown split '{k}' (known: {', '.join(SPLITS)})")
        splits[k] = section(P, f"splits.{k}", v, SplitConfig, {
            "views": lambda w, v: number(P, w, v, int, 0), "seed": lambda w, v: number(P, w, v, int, 0)})
    seeds = [s.seed for s in splits.values()]
    if len(set(seeds)) != len(seeds):
        raise InputError(P, "splits: seeds must differ between splits (disjoint scenes)")
    return splits


def _parse_scene(P: Path, data) -> SceneConfig:
    scene = section(P, "scene", data, SceneConfig, {
        "distance_mm": lambda w, v: number_range(P, w, v, float, 1.0),
        "rotation": lambda w, v: choice(P, w, v, ROTATIONS),
        "elevation_deg": lambda w, v: number_range(P, w, v, float, 0.0),
        "objects_per_image": lambda w, v: number_range(P, w, v, int, 1),
        "distractors": lambda w, v: number_range(P, w, v, int, 0),
        "min_visible_fraction": lambda w, v: number(P, w, v, float, 0.0, 1.0),
        "screen_offset_mm": lambda w, v: number(P, w, v, float, 0.0, lo_open=True),
        "screen_depth_mm": lambda w, v: None if v is None else number(P, w, v, float, 0.0, lo_open=True),
        "max_tries": lambda w, v: number(P, w, v, int, 1),
        "kind": lambda w, v: choice(P, w, v, SCENE_KINDS),
        "table_half_mm": lambda w, v: number(P, w, v, float, 0.0, lo_open=True),
        "drop_area_mm": lambda w, v: number(P, w, v, float, 0.0, lo_open=True),
        "roll_deg": lambda w, v: number_range(P, w, v, float, -180.0),
        "sky_strength": lambda w, v: number_range(P, w, v, float, 0.0),
        "sun_elevation_deg": lambda w, v: number_range(P, w, v, float, 0.0),
        "area_lights": lambda w, v: number_range(P, w, v, int, 0),
        "walls": lambda w, v: boolean(P, w, v),
        "floor": lambda w, v: boolean(P, w, v),
        "textures": lambda w, v: choice(P, w, v, ("bank", "plain")),
        **{key: lambda w, v: None if v is None else string(P, w, v, nonempty=True) for key in ASSET_FOLDERS},
        "hdri_strength": lambda w, v: number_range(P, w, v, float, 0.0)})
    for key, suffixes in ASSET_FOLDERS.items():   # folders resolved against the config's, each with a usable file
        if getattr(scene, key) is not None:
            d = _existing_dir(P, getattr(scene, key), f"scene.{key} is not a folder")
            if not asset_files(d, suffixes):
                raise InputError(d, f"scene.{key}: no {'/'.join(suffixes)} files in the folder")
            scene = dataclasses.replace(scene, **{key: str(d)})
    if scene.kind == "tabletop":
        check_camera_ranges(P, scene.distance_mm, scene.elevation_deg, scene.roll_deg)
        if scene.drop_area_mm >= scene.table_half_mm:
            raise InputError(P, f"scene.drop_area_mm: {scene.drop_area_mm} mm reaches beyond the table "
                                f"(table_half_mm {scene.table_half_mm})")
    # every object centre lies at camera z >= distance_mm[0] and has a volume: a screen there or nearer is
    # never behind all of them (scenes.screen.sample_scene would redraw until it gives up)
    if scene.screen_depth_mm is not None and scene.screen_depth_mm <= scene.distance_mm[0]:
        raise InputError(P, f"scene.screen_depth_mm: {scene.screen_depth_mm} mm is not behind the objects "
                            f"(their centres stand at {scene.distance_mm[0]} mm or farther, scene.distance_mm)")
    return scene


def _parse_render(P: Path, data) -> RenderConfig:
    """The `render:` section: the recipe's keys into a MatteRecipe, the others into the RenderConfig that holds it."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise err(P, "render", f"expected a mapping, got {type(data).__name__}")
    recipe_keys = {f.name for f in dataclasses.fields(MatteRecipe)}
    check_keys(P, "render", data, {f.name for f in dataclasses.fields(RenderConfig)} - {"matte"} | recipe_keys)
    matte = section(P, "render", {k: v for k, v in data.items() if k in recipe_keys}, MatteRecipe, {
        "rho_samples": lambda w, v: number(P, w, v, int, 1),
        "rho_noise_threshold": lambda w, v: number(P, w, v, float, 0.0, 1.0),
        "stack_frames": lambda w, v: boolean(P, w, v),
        "rho_estimator": lambda w, v: choice(P, w, v, RHO_ESTIMATORS),
        "code_subpixel": lambda w, v: number(P, w, v, int, 1, 16),
        "code_margin": lambda w, v: number(P, w, v, int, 0)})
    render = section(P, "render", {k: v for k, v in data.items() if k not in recipe_keys}, RenderConfig, {
        "ior": lambda w, v: number_range(P, w, v, float, 1.0) if isinstance(v, (list, tuple)) else number(
            P, w, v, float, 1.0),
        "backgrounds": lambda w, v: choice(P, w, v, ("procedural", "dir")),
        "rgb_samples": lambda w, v: number(P, w, v, int, 1),
        "denoise": lambda w, v: boolean(P, w, v),
        "denoise_quality": lambda w, v: None if v is None else choice(P, w, v, ("high", "balanced", "fast")),
        "light_count": lambda w, v: number_range(P, w, v, int, 0),
        "world_strength": lambda w, v: number_range(P, w, v, float, 0.0),
        "crease_deg": lambda w, v: number(P, w, v, float, 0.0, 180.0),
        "exposure_ev": lambda w, v: number_range(P, w, v, float, -10.0),
        "white_balance": lambda w, v: _fraction_range(P, w, v),
        "blur_px": lambda w, v: number_range(P, w, v, float, 0.0),
        "noise": lambda w, v: _fraction_range(P, w, v),
        "jpeg_quality": lambda w, v: None if v is None else _quality_range(P, w, v)})
    render = dataclasses.replace(render, matte=matte)
    if render.backgrounds == "dir":
        if not render.backgrounds_dir:
            raise InputError(P, "render.backgrounds is 'dir' but render.backgrounds_dir is not set")
        d = _existing_dir(P, render.backgrounds_dir, "render.backgrounds_dir is not a folder")
        render = dataclasses.replace(render, backgrounds_dir=str(d))
    return render


def _fraction_range(P, where: str, v) -> tuple:
    lo, hi = number_range(P, where, v, float, 0.0)
    if hi > 1.0:
        raise err(P, where, f"max {hi} > 1")
    return lo, hi


def _quality_range(P, where: str, v) -> tuple:
    lo, hi = number_range(P, where, v, int, 1)
    if hi > 100:
        raise err(P, where, f"max {hi} > 100 (JPEG quality is 1-100)")
    return lo, hi


def parse_render_section(source, data) -> RenderConfig:
    """A `render:` mapping checked as a dataset config's (annotate's `--set render.KEY=VALUE`)."""
    return _parse_render(Path(str(source)), data)


def check_camera_ranges(where: str, distance_mm, elevation_deg, roll_deg) -> None:
    """One line naming the first impossible range (`where`: the config file or caller)."""
    for key, (lo, hi), low, high in (("distance_mm", distance_mm, 1e-9, math.inf),
                                     ("elevation_deg", elevation_deg, -90.0, 90.0),
                                     ("roll_deg", roll_deg, -180.0, 180.0)):
        if not lo <= hi:
            raise InputError(where, f"scene.{key}: min {lo} > max {hi}")
        if lo < low or hi > high:
            raise InputError(where, f"scene.{key}: [{lo}, {hi}] is outside [{low}, {high}]")


MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
HDRI_SUFFIXES = (".hdr", ".exr")
ASSET_FOLDERS = {"table_textures_dir": IMAGE_SUFFIXES, "distractors_dir": MESH_SUFFIXES, "hdri_dir": HDRI_SUFFIXES}


def asset_files(folder, suffixes) -> list[str]:
    """The files below `folder` with one of `suffixes`, sorted (the order the samplers index)."""
    return sorted(str(p) for p in Path(folder).rglob("*") if p.is_file() and p.suffix.lower() in suffixes)


def _named_model(o: ObjectConfig, models_dir: str | None) -> str | None:
    """models_dir/NAME.{ply,obj,stl,off} of an object given by name only (README: files named like the objects
    are used); two candidates are ambiguous."""
    if not models_dir:
        return None
    found = [p for p in sorted(Path(models_dir).iterdir()) if p.stem == o.name and p.suffix.lower() in MESH_SUFFIXES]
    if len(found) > 1:
        raise InputError(Path(models_dir), f"object '{o.name}': several model files match "
                                           f"({', '.join(p.name for p in found)}); keep one or set objects[].file")
    return found[0].name if found else None


def _resolve_object(o: ObjectConfig, cfg_like, cfg_path: Path) -> ObjectConfig:
    if o.file is None:
        named = _named_model(o, cfg_like.models_dir)
        if named is None:
            return o
        o = dataclasses.replace(o, file=named)
    p = Path(o.file)
    if not p.is_absolute():
        base = Path(cfg_like.models_dir) if cfg_like.models_dir else cfg_path.parent
        p = base / p
    if not p.is_file():
        raise InputError(p, f"model file of object '{o.name}' not found")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(p, "model must be .ply, .obj, .stl or .off")
    return dataclasses.replace(o, file=str(p.resolve()))


def _symmetries(path, where, v):
    if not isinstance(v, list):
        raise err(path, where, "expected a list of 4x4 transforms (16 numbers each, row-major, mm)")
    out = []
    for s in v:
        flat = [x for row in s for x in row] if s and isinstance(s[0], list) else s
        if len(flat) != 16:
            raise err(path, where, "each symmetry must have 16 numbers (4x4 row-major)")
        out.append([number(path, where, x) for x in flat])
    return out


def _continuous_symmetries(path, where, v):
    """BOP's symmetries_continuous: [{axis: [x, y, z], offset: [x, y, z] mm (default 0)}]; axes are normalised.
    null keeps the default (the z axis for revolved stand-ins)."""
    if v is None:
        return None
    if not isinstance(v, list):
        raise err(path, where, "expected a list of {axis: [x, y, z], offset: [x, y, z]} (offset in mm)")
    out = []
    for i, s in enumerate(v):
        w = f"{where}[{i}]"
        if not isinstance(s, dict) or "axis" not in s or set(s) - {"axis", "offset"}:
            raise err(path, w, "expected {axis: [x, y, z]} with an optional offset: [x, y, z] (mm)")
        vec = {}
        for key in ("axis", "offset"):
            val = s.get(key, [0, 0, 0])
            if not isinstance(val, list) or len(val) != 3:
                raise err(path, f"{w}.{key}", f"expected 3 numbers, got {val!r}")
            vec[key] = [number(path, f"{w}.{key}", x) for x in val]
        norm = math.sqrt(sum(x * x for x in vec["axis"]))
        if norm == 0:
            raise err(path, f"{w}.axis", "must not be the zero vector")
        out.append({"axis": [x / norm for x in vec["axis"]], "offset": vec["offset"]})
    return out


def load_config(path, models_dir=None, overrides=()) -> DatasetConfig:
    """Read and validate a YAML dataset config and its `base:` chain (config_tree); `models_dir` (from the command
    line) replaces the config's; `overrides`: `--set KEY=VALUE` texts (e.g. `scene.distance_mm=[300, 400]`,
    `splits.test.views=20`), each refused in one line naming it. Relative folders resolve against the file."""
    path = resolve_config(path, "dataset").resolve()
    data = read_config_file(path)
    if models_dir is not None:
        data = dict(data, models_dir=str(Path(models_dir).resolve()))

    def validate(d, label):
        try:
            return parse_config(d, path)
        except InputError as e:
            if label is None:
                raise
            raise InputError(label, e.problem) from None

    return with_overrides(data, overrides, (), validate)
