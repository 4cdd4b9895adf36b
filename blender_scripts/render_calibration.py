"""Gray-code calibration renders inside Blender (run by matting_render.render as a subprocess).

Job: {"views": [MatteView as dict, ...], "threads": N}, each view rebuilt into a `matting_render.render.MatteView`.
Per view it writes a frame folder (docs/FORMATS.md): code frames rendered with a refraction-only BSDF at 1 sample
(one exact ray per pixel centre), white and black frames, the silhouette from the object-index pass, and the rho
frame: a Glass BSDF in front of a white screen at many samples. The scene is built once; per frame only the
screen's texture images are swapped.

The screen (`bcommon.Screen`) shows a pattern through two 1-D textures (one texel row for x patterns, one texel
column for y patterns) added together: a packed frame may hold x and y patterns in different channels.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bcommon as bc  # noqa: E402
import bpy  # noqa: E402
import numpy as np  # noqa: E402

from matting_render.graycode import CodeSpace, frame_plan, manifest  # noqa: E402
from matting_render.io import write_gray_exr, write_json  # noqa: E402
from matting_render.render import MatteView, from_dict  # noqa: E402

# Ground truth: every path runs to max_bounces (no Russian roulette), see bcommon.setup_cycles.
BOUNCE_SETTINGS = ("max_bounces", "transmission_bounces", "glossy_bounces", "transparent_max_bounces",
                   "min_light_bounces", "min_transparent_bounces")


class Stage:
    """What every view shares: the scene and screen, one object per mesh file, one material per glass recipe."""

    def __init__(self, threads: int):
        self.scene = bc.reset_scene()
        bc.setup_cycles(self.scene, samples=1, threads=threads)
        bc.enable_passes(self.scene, object_index=True)
        self.screen = bc.Screen(self.scene)
        self.cam = None
        self.meshes: dict = {}      # (mesh_path, crease_deg) -> (object, normals.ShadingMesh)
        self.materials: dict = {}   # (ior, roughness, code_bsdf) -> material

    def set_camera(self, view: MatteView) -> None:
        if self.cam is not None:
            bpy.data.objects.remove(self.cam, do_unlink=True)
        self.cam = bc.setup_camera(self.scene, view.K, view.width, view.height)

    def show_object(self, view: MatteView):
        """The view's mesh alone (imported on first use), posed, in the view's glass; (object, ShadingMesh)."""
        for o, _ in self.meshes.values():
            o.hide_render = True
        key = (view.mesh_path, view.crease_deg)
        if key not in self.meshes:
            obj, tm = bc.import_mesh(self.scene, view.mesh_path, name=f"object_{len(self.meshes)}",
                                     crease_deg=view.crease_deg)
            obj.pass_index = 1
            self.meshes[key] = (obj, tm)
        obj, tm = self.meshes[key]
        obj.hide_render = False
        obj.matrix_world = bc.pose_matrix(view.R, view.t)
        mat = self.material(view)
        if not obj.data.materials or obj.data.materials[0] != mat:
            bc.set_material(obj, mat)
        return obj, tm

    def material(self, view: MatteView):
        key = (view.ior, view.roughness, view.code_bsdf)
        if key not in self.materials:
            self.materials[key] = bc.calibration_glass(f"calib_{len(self.materials)}", view.ior, view.roughness,
                                                       glass_bsdf=view.code_bsdf == "glass")
        return self.materials[key]


def roi_of(view: MatteView, verts_mm) -> list[int]:
    W, H = view.width, view.height
    if view.full_frame:
        return [0, 0, W, H]
    uv, z = bc.project_vertices(view.K, view.R, view.t, verts_mm)
    if (z <= 0).any():
        raise bc.InputError(view.mesh_path, "the posed mesh is not entirely in front of the camera")
    m = view.roi_margin
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - m, 0, W))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + m + 1, 0, W))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - m, 0, H))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + m + 1, 0, H))
    return [x0, y0, x1, y1]


def render_frames(scene, screen, obj, view: MatteView, cs: CodeSpace, out: Path) -> tuple[int, dict]:
    """Code, black, white (-> mask.exr), rho and screen-image frames; (renders made, manifest extras)."""
    renders = 0

    def render(name):
        nonlocal renders
        renders += 1
        return bc.render_exr(scene, out / name)

    bc.set_switch(obj, "mr_glass", 0.0)
    scene.cycles.samples = view.code_samples
    for i, frame in enumerate(frame_plan(cs, view.packed, view.inverse)):
        screen.show_frame(frame, view.packed)
        render(f"code_{i:03d}.exr")
    screen.show_level(0.0)
    render("black.exr")
    screen.show_level(1.0)
    passes = render("white.exr")
    write_gray_exr(out / "mask.exr", (passes["Object Index"] > 0.5).astype(np.float32))
    # rho: the Glass BSDF in front of the white screen, many samples (the only stochastic frame).
    bc.set_switch(obj, "mr_glass", 1.0)
    scene.cycles.samples = view.rho_samples
    render("rho.exr")
    extra = {}
    for j, photo in enumerate(view.screen_images):
        screen.show_photo(photo, view.width, view.height)
        render(f"screen_{j:03d}.exr")
        extra.setdefault("screen_images", []).append({"image": photo, "file": f"screen_{j:03d}.exr"})
    return renders, extra


def view_manifest(view: MatteView, cs: CodeSpace, roi: list[int], extra: dict) -> dict:
    renderer = {"engine": "CYCLES", "blender": bpy.app.version_string, "code_samples": view.code_samples,
                "rho_samples": view.rho_samples, "bsdf_code": view.code_bsdf, "bsdf_rho": "glass", "ior": view.ior,
                "screen_depth_mm": view.screen_depth, "pixel_filter": "gaussian 0.01 (pixel centre)"}
    return manifest(cs, view.packed, "exr", roi=roi, inverse=view.inverse, rho="rho.exr", rho_reference=None,
                    mask="mask.exr", renderer=renderer, **extra)


def render_view(stage: Stage, view: MatteView) -> dict:
    t0 = time.perf_counter()
    W, H = view.width, view.height
    stage.set_camera(view)
    obj, tm = stage.show_object(view)
    for attr in BOUNCE_SETTINGS:
        setattr(stage.scene.cycles, attr, view.max_bounces)
    cs = CodeSpace(W, H, view.subpixel, view.margin, view.code_kind)
    stage.screen.place(view.K, cs, view.screen_depth)
    roi = roi_of(view, np.asarray(tm.vertices))
    bc.set_border(stage.scene, None if roi == [0, 0, W, H] else roi, W, H)
    out = Path(view.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renders, extra = render_frames(stage.scene, stage.screen, obj, view, cs, out)
    write_json(out / "manifest.json", view_manifest(view, cs, roi, extra))
    return {"out_dir": str(out), "renders": renders, "seconds": time.perf_counter() - t0, "roi": roi}


def main(job):
    views = [from_dict(MatteView, v, f"views[{i}]") for i, v in enumerate(job["views"])]  # all checked first
    stage = Stage(int(job["threads"]))
    return {"views": [render_view(stage, v) for v in views]}


if __name__ == "__main__":
    bc.run_main(main)
