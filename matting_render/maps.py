"""The output maps of a dataset, one table: each map's folder, file suffix, what makes it, who writes it and its
contact-sheet panel. bop (paths), the writer (`render`), annotate, the temp-file sweep and viz iterate `MAPS`;
adding a map is its row here, its writer in dataset/instance_files.py and, when it needs one, its Blender pass
(docs/ARCHITECTURE.md, "How to add"). Import-light: bop imports it."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class OutputMap:
    name: str               # its folder in a scene folder, and the kind bop.map_path / Instance.path take
    suffix: str             # ".png" or ".exr"
    per_instance: bool      # IMID_GTIDX files (one per GT instance), else IMID files (one per image)
    source: str             # what its writer reads: render_scene.py's raw.npz keys, or "matte" (decoded frames)
    writer: str             # its function in dataset/instance_files.py: writer(path, instance_files.Passes)
    render: bool = True     # `render` writes it
    annotate: bool = False  # `annotate` writes it
    panel: str | None = None   # its contact-sheet panel: the drawing in tools/viz.py PANEL_DRAW; None: none


# In contact-sheet column order (viz iterates the table).
MAPS = (
    OutputMap("rgb", ".png", False, "rgb", "write_rgb", panel="rgb"),
    OutputMap("depth", ".png", False, "index, position", "write_depth"),
    OutputMap("flow", ".exr", True, "matte", "write_flow", annotate=True, panel="flow"),
    OutputMap("rho", ".exr", True, "matte", "write_rho", annotate=True, panel="gray"),
    OutputMap("mask", ".png", True, "amodal_index_k or index", "write_mask", panel="mask"),
    OutputMap("mask_visib", ".png", True, "index", "write_mask_visib", panel="mask"),
    OutputMap("xyz", ".exr", True, "amodal_position_k or position, amodal_index_k or index", "write_xyz",
              annotate=True, panel="xyz"),
    # annotate's silhouette of the matte: a real dataset's mask/ is its own, never replaced
    OutputMap("mask_matte", ".png", True, "matte", "write_mask_matte", render=False, annotate=True),
)
BY_NAME = {m.name: m for m in MAPS}

RENDERED = tuple(m for m in MAPS if m.render)
ANNOTATED = tuple(m for m in MAPS if m.annotate)
PANELS = tuple(m for m in MAPS if m.panel)
