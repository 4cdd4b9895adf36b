"""The records of a sampled scene (numpy-free): the glass instances, distractors, lights, the table of a tabletop
scene and the Scene that holds them. Every kind's sampler returns them; they travel to Blender as they are
(`render.SceneImage`) and `blender_scripts/` rebuild them with `render.from_dict`."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class Instance:
    obj_id: int
    R: list           # 3x3 row-major lists (JSON-ready)
    t: list           # mm
    ior: float | None = None   # this instance's glass (render.ior's draw when a range); None: its object's


@dataclass
class Distractor:
    kind: str         # box | cylinder | mesh
    size: list        # mm (x, y, z extents; a mesh's: its box's after scaling)
    R: list
    t: list
    color: list       # linear RGB
    roughness: float = 0.6
    metallic: float = 0.0
    mesh_path: str = ""   # kind mesh: the file, centred on its box and scaled by `scale`
    scale: float = 1.0


def distractor_mesh(d: Distractor):
    """The distractor's mesh (mm, centred at its origin): a box of its size, a cylinder (48 sections), or its mesh
    file centred on its bounding box and scaled."""
    import trimesh
    sx, _, sz = d.size
    if d.kind == "mesh":
        from ..io import read_mesh
        m = read_mesh(d.mesh_path)
        m.apply_translation(-m.bounds.mean(0))
        m.apply_scale(d.scale)
        return m
    if d.kind == "box":
        return trimesh.creation.box(extents=list(d.size))
    return trimesh.creation.cylinder(radius=sx / 2, height=sz, sections=48)


@dataclass
class Light:
    position: list    # camera frame, mm
    power_w: float
    color: list


@dataclass
class AreaLight:
    """A square area light above a table (table frame, mm), facing the table's centre."""

    position: list
    size_mm: float
    power_w: float
    color: list


@dataclass
class Tabletop:
    """A table under a SceneImage's bodies, lit by a sky and area lights, instead of the calibration screen.
    The table frame: z up, its top the plane z = 0, centred at the origin (docs/SCENES.md)."""

    R: list               # table frame -> OpenCV camera
    t: list               # mm
    half_mm: float        # the table top is 2 half_mm square
    colors: list          # two linear RGB colours of its procedural texture
    roughness: float
    texture_cells_per_m: float
    sun_elevation_deg: float
    sun_azimuth_deg: float
    sky_strength: float
    area_lights: list[AreaLight] = field(default_factory=list)
    texture: str = ""                 # a photo for the table top instead of the procedural texture
    texture_tile_mm: float = 500.0    # the photo's side on the table (repeated by mirroring)
    texture_rotation_deg: float = 0.0
    walls: bool = False               # one-sided walls along the table's edges (see-through from outside)
    wall_color: list = field(default_factory=lambda: [0.6, 0.6, 0.6])
    hdri: str = ""                    # an environment map instead of the sky
    hdri_rotation_deg: float = 0.0    # about the table's up
    hdri_strength: float = 1.0
    floor: bool = False               # a floor plane FLOOR_BELOW_MM under the table top, to the horizon
    # scene.textures bank (scenes/textures.py dicts): the table's, the walls' and the floor's looks; {} keeps the
    # procedural table (colors), the walls' one colour and a grey floor
    table_look: dict = field(default_factory=dict)
    wall_look: dict = field(default_factory=dict)
    floor_look: dict = field(default_factory=dict)


@dataclass
class Scene:
    im_id: int
    instances: list[Instance]
    distractors: list[Distractor] = field(default_factory=list)
    screen_depth: float = 0.0          # mm, camera z of the background / code screen
    lights: list[Light] = field(default_factory=list)
    world_color: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    world_strength: float = 0.0
    background_seed: int = 0
    tabletop: Tabletop | None = None   # the table of a tabletop scene (docs/SCENES.md), else None
    kind: str = "screen"               # the kind that sampled it (scenes.kinds.KINDS)
    # what the writer and the loader need to know: False, the objects stand in front of the screen showing a
    # background image (written per image; reflow6d may swap it through the matte); True, the RGB is kept as
    # rendered (a table, clutter) and scene_rfa.json names the kind
    keeps_rgb: bool = False

    def to_dict(self) -> dict:
        return asdict(self)
