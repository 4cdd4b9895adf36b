"""Gray-code calibration renders inside Blender (run by matting_render.render.jobs as a subprocess).

Job: {"views": [MatteView as dict, ...], "threads": N, "device": D}, each view rebuilt into a
`matting_render.render.jobs.MatteView`. Per view it writes a frame folder (docs/FORMATS.md): code frames rendered with a
refraction-only BSDF at 1 sample (one exact ray per pixel centre), white and black frames, the silhouette from the
object-index pass, and the rho frame: a Glass BSDF in front of a white screen at many samples (Cycles' adaptive
sampling stops converged pixels).
The scene is built once. The code, white and black frames come from one render (`stacked`, the default): a stack
of see-through screen layers, one per frame, each emitting into its own light group (`bscreen.ScreenStack`);
unstacked, one render per frame, swapping the screen's texture images.

The screen (`bscreen.Screen`) shows a pattern through two 1-D textures (one texel row for x patterns, one texel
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
import bscreen  # noqa: E402
import numpy as np  # noqa: E402

from matting_render.io import write_gray_exr, write_json, write_rgb_exr  # noqa: E402
from matting_render.matte.graycode import CodeSpace, frame_plan, manifest  # noqa: E402
from matting_render.matte.recipe import RHO_MIN_SAMPLES  # noqa: E402
from matting_render.render.jobs import MatteView, from_dict  # noqa: E402

# Ground truth: every path runs to max_bounces (no Russian roulette), see bcommon.setup_cycles.
BOUNCE_SETTINGS = ("max_bounces", "transmission_bounces", "glossy_bounces", "transparent_max_bounces",
                   "min_light_bounces", "min_transparent_bounces")


class Stage:
    """What every view shares: the scene and screen, one object per mesh file, one material per glass recipe."""

    def __init__(self, hw: dict):
        self.scene = bc.reset_scene()
        bc.setup_cycles(self.scene, samples=1, **hw)
        bc.enable_passes(self.scene, object_index=True)
        self.screen = bscreen.Screen(self.scene)
        self.stack = bscreen.ScreenStack(self.scene)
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


def adaptive_rho(view: MatteView) -> bool:
    """Adaptive sampling pays only beyond its minimum sample count."""
    return view.recipe.rho_noise_threshold > 0 and view.recipe.rho_samples > RHO_MIN_SAMPLES


def splits_rho(view: MatteView) -> bool:
    """The split rho needs the stack's front layer and the refraction-only code BSDF."""
    return view.recipe.stack_frames and view.recipe.rho_estimator == "split" and view.code_bsdf == "refraction"


def render_frames(stage: Stage, obj, view: MatteView, cs: CodeSpace, out: Path, stage_s: dict) -> tuple[int, dict]:
    """Code, black, white (-> mask.exr), rho and screen-image frames; (renders made, manifest extras). Adds the
    seconds per frame kind to `stage_s`."""
    scene, screen = stage.scene, stage.screen
    renders = 0

    def render(name, kind=None):
        nonlocal renders
        renders += 1
        t0 = time.perf_counter()
        passes = bc.render_exr(scene, out / name)
        kind = kind or name.split("_")[0].split(".")[0]
        stage_s[kind] = stage_s.get(kind, 0.0) + time.perf_counter() - t0
        return passes

    frames = frame_plan(cs, view.packed, view.inverse)
    bc.set_switch(obj, "mr_glass", 0.0)
    scene.cycles.samples = view.code_samples
    if view.recipe.stack_frames:
        # Every code frame, white and black in one render: a stack of see-through layers, a light group each.
        bc.set_hidden(screen.obj, True)
        names = stage.stack.show(view.K, cs, view.screen_depth, frames, view.packed)
        stage.stack.front_opaque(False)
        scene.cycles.transparent_max_bounces = max(view.max_bounces, len(names) + 1)
        passes = render("stack.exr", "code")
        scene.cycles.transparent_max_bounces = view.max_bounces
        t0 = time.perf_counter()
        files = ["white.exr", "black.exr"] + [f"code_{i:03d}.exr" for i in range(len(frames))]
        for file, name in zip(files, names, strict=True):
            write_rgb_exr(out / file, passes[name][..., :3])
        (out / "stack.exr").unlink()
        stage_s["write"] = time.perf_counter() - t0
        stage.stack.front_opaque(True)   # the white layer alone: the rho screen
    else:
        stage.stack.hide()
        bc.set_hidden(screen.obj, False)
        for i, frame in enumerate(frames):
            screen.show_frame(frame, view.packed)
            render(f"code_{i:03d}.exr")
        screen.show_level(0.0)
        render("black.exr")
        screen.show_level(1.0)
        passes = render("white.exr")
    write_gray_exr(out / "mask.exr", (passes["Object Index"] > 0.5).astype(np.float32))
    c = scene.cycles
    split = splits_rho(view)
    if split:
        # rho = the principal path's transmittance, exact (1 sample, refraction weighted by 1 - Fresnel) + the
        # paths with a reflection, sampled (Glass BSDF, the white screen lit for them only)
        bc.set_switch(obj, "mr_fresnel", 1.0)
        principal = render("principal.exr")["Combined"][..., :3]
        bc.set_switch(obj, "mr_fresnel", 0.0)
        stage.stack.front_opaque(True, remainder=True)
    # rho: the Glass BSDF in front of the white screen, many samples (the only stochastic frame).
    bc.set_switch(obj, "mr_glass", 1.0)
    c.samples = view.recipe.rho_samples
    c.use_adaptive_sampling = adaptive_rho(view)
    if c.use_adaptive_sampling:
        c.adaptive_threshold = view.recipe.rho_noise_threshold
        c.adaptive_min_samples = min(view.recipe.rho_samples, RHO_MIN_SAMPLES)
    rho = render("rho.exr")["Combined"][..., :3]
    c.use_adaptive_sampling = False
    if split:
        stage.stack.front_opaque(True)
        # rho's R: the reflected paths, G: every path (the Glass BSDF's own estimate). Where the exact path does
        # not reach the screen (total internal reflection, or a ray Cycles drops at a grazing exit; the flow is
        # invalid there too), the principal share is not known: the Glass BSDF's estimate stands.
        T = principal[..., 0]
        est = np.where(T > 0, T + rho[..., 0], rho[..., 1])
        write_rgb_exr(out / "rho.exr", np.repeat(est[..., None], 3, -1))
        (out / "principal.exr").unlink()
    extra = {}
    if view.screen_images:
        stage.stack.hide()
        bc.set_hidden(screen.obj, False)
    for j, photo in enumerate(view.screen_images):
        screen.show_photo(photo, view.width, view.height)
        render(f"screen_{j:03d}.exr")
        extra.setdefault("screen_images", []).append({"image": photo, "file": f"screen_{j:03d}.exr"})
    return renders, extra


def view_manifest(view: MatteView, cs: CodeSpace, roi: list[int], extra: dict) -> dict:
    renderer = {"engine": "CYCLES", "blender": bpy.app.version_string, "code_samples": view.code_samples,
                "rho_samples": view.recipe.rho_samples,
                "rho_noise_threshold": view.recipe.rho_noise_threshold if adaptive_rho(view) else 0.0,
                "frames_stacked": view.recipe.stack_frames, "rho_estimator": "split" if splits_rho(view) else "glass",
                "bsdf_code": view.code_bsdf, "bsdf_rho": "glass", "ior": view.ior,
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
    stage.scene.cycles.seed = view.seed
    cs = CodeSpace(W, H, view.recipe.code_subpixel, view.recipe.code_margin, view.code_kind)
    stage.screen.place(view.K, cs, view.screen_depth)   # the stack places its own layers
    roi = roi_of(view, np.asarray(tm.vertices))
    bc.set_border(stage.scene, None if roi == [0, 0, W, H] else roi, W, H)
    out = Path(view.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stage_s = {"setup": time.perf_counter() - t0}
    renders, extra = render_frames(stage, obj, view, cs, out, stage_s)
    write_json(out / "manifest.json", view_manifest(view, cs, roi, extra))
    return {"out_dir": str(out), "renders": renders, "seconds": time.perf_counter() - t0, "roi": roi,
            "stage_s": stage_s}


def main(job):
    views = [from_dict(MatteView, v, f"views[{i}]") for i, v in enumerate(job["views"])]  # all checked first
    stage = Stage(bc.job_hardware(job))
    return {"views": [render_view(stage, v) for v in views]}


if __name__ == "__main__":
    bc.run_main(main)
