"""Scene kinds: `scene.kind` of a dataset config -> its sampler. A sampler takes (cfg, models {obj_id: (mesh file,
trimesh in mm)}, split seed, images [(im_id, scratch folder)], threads) and returns one `records.Scene` per image,
the same whatever the images are batched with. A new kind: a module here, a row below, its keys in
config.SceneConfig (docs/ARCHITECTURE.md, "How to add")."""
from __future__ import annotations

from . import screen, tabletop

KINDS = {
    "screen": screen.sample_scenes,
    "tabletop": tabletop.sample_tabletops,
}
