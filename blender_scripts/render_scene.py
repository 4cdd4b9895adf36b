"""Per-image dataset renders inside Blender (run by matting_render.dataset as a subprocess).

Job: {"images": [image, ...], "threads": N}; per image it writes `out_dir/raw.npz` with
  rgb       HxWx3 float32, linear: the glass objects (Glass BSDF) and distractors in front of the background
            screen, random point lights and world colour, `rgb_samples` samples, optional denoising;
  index     HxW int16: object pass index of the first surface hit (0 screen / nothing, k+1 instance k,
            1000+j distractor j), one exact ray per pixel centre;
  position  HxWx3 float32: OpenCV camera coordinates (mm) of that first hit (Position pass);
  and, when the image has more than one body, amodal_index_k / amodal_position_k per instance k (rendered with
  every other body hidden). With a single body the full-scene passes are the amodal ones.
The background screen is the Gray-code calibration screen (render_calibration.Screen) in photo mode, so pixel
(u, v) of the background image is what the camera sees at (u, v) without the objects, exactly as in the matte.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import bcommon as bc  # noqa: E402
from render_calibration import Screen  # noqa: E402
from matting_render.graycode import CodeSpace  # noqa: E402

DISTRACTOR_INDEX = 1000


def distractor_mesh(d):
    import trimesh
    sx, sy, sz = d["size"]
    if d["kind"] == "box":
        return trimesh.creation.box(extents=[sx, sy, sz])
    m = trimesh.creation.cylinder(radius=sx / 2, height=sz, sections=48)
    return m


def diffuse_material(name, color):
    mat = bpy.data.materials.new(name)
    bc.enable_nodes(mat)
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.6
    return mat


def set_world(scene, color, strength):
    bg = scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = float(strength)


def add_lights(scene, lights):
    objs = []
    for i, L in enumerate(lights):
        data = bpy.data.lights.new(f"light_{i}", type="POINT")
        data.energy = float(L["power_w"])
        data.color = tuple(L["color"])
        data.shadow_soft_size = 0.05   # 5 cm spheres: visible in the glass as highlights
        o = bpy.data.objects.new(f"light_{i}", data)
        x, y, z = np.asarray(L["position"], np.float64) * bc.MM
        o.location = (x, -y, -z)
        scene.collection.objects.link(o)
        objs.append(o)
    return objs


def data_passes(scene, passes) -> tuple[np.ndarray, np.ndarray]:
    """Object index (int16) and OpenCV camera-frame position (mm) from a render's passes."""
    idx = np.rint(passes["Object Index"]).astype(np.int16)
    p = passes["Position"][..., :3].astype(np.float64) / bc.MM
    pos = np.stack([p[..., 0], -p[..., 1], -p[..., 2]], -1).astype(np.float32)  # camera at origin, identity
    return idx, pos


def project_box(K, R, t, vertices_mm, margin: int = 6):
    uv, z = bc.project_vertices(K, R, t, np.asarray(vertices_mm))
    if (z <= 0).any():
        raise bc.InputError("scene", "a body reaches behind the camera")
    return (np.floor(uv[:, 0].min()) - margin, np.floor(uv[:, 1].min()) - margin,
            np.ceil(uv[:, 0].max()) + margin + 1, np.ceil(uv[:, 1].max()) + margin + 1)


def union_roi(boxes, W, H):
    """[x0, y0, x1, y1] covering every box, clipped to the image (at least one pixel)."""
    b = np.asarray(boxes, np.float64)
    x0, y0 = int(np.clip(b[:, 0].min(), 0, W - 1)), int(np.clip(b[:, 1].min(), 0, H - 1))
    x1, y1 = int(np.clip(b[:, 2].max(), x0 + 1, W)), int(np.clip(b[:, 3].max(), y0 + 1, H))
    return [x0, y0, x1, y1]


def paste(a, roi, W, H, fill):
    x0, y0, x1, y1 = roi
    outa = np.full((H, W) + a.shape[2:], fill, a.dtype)
    outa[y0:y1, x0:x1] = a
    return outa


def background_values(path):
    """The screen's emission as the render shows it: the 8-bit background values / 255 (Non-Color)."""
    from matting_render.io import read_image, to_unit_float
    return to_unit_float(read_image(path))[..., :3].copy()


def render_image(scene, img, cache, threads):
    W, H = int(img["width"]), int(img["height"])
    out = Path(img["out_dir"])
    out.mkdir(parents=True, exist_ok=True)
    cam = bc.setup_camera(scene, img["K"], W, H)
    screen = cache.get("screen") or Screen(scene)
    cache["screen"] = screen
    screen.obj.pass_index = 0
    cs = CodeSpace(W, H, 1, int(img.get("margin", 0)))
    screen.place(img["K"], cs, float(img["screen_depth"]))
    screen.show_photo(img["background"], W, H)
    set_world(scene, img["world_color"], img["world_strength"])
    lights = add_lights(scene, img["lights"])

    bodies, boxes = [], []  # Blender objects (instances first, then distractors), their projected boxes
    for k, inst in enumerate(img["objects"]):
        key = inst["mesh_path"]
        if key not in cache["meshes"]:
            cache["meshes"][key] = bc.load_trimesh(key)
        tm = cache["meshes"][key]
        obj = bc.mesh_object(scene, f"inst_{k}", tm.vertices, tm.faces, np.asarray(tm.vertex_normals))
        bc.set_material(obj, bc.glass_material(f"glass_{k}", float(inst["ior"])))
        obj.matrix_world = bc.pose_matrix(inst["R"], inst["t"])
        obj.pass_index = k + 1
        bodies.append(obj)
        boxes.append(project_box(img["K"], inst["R"], inst["t"], tm.vertices))
    for j, d in enumerate(img.get("distractors", [])):
        tm = distractor_mesh(d)
        obj = bc.mesh_object(scene, f"distractor_{j}", tm.vertices, tm.faces)
        obj.data.shade_flat()
        bc.set_material(obj, diffuse_material(f"diffuse_{j}", d["color"]))
        obj.matrix_world = bc.pose_matrix(d["R"], d["t"])
        obj.pass_index = DISTRACTOR_INDEX + j
        bodies.append(obj)
        boxes.append(project_box(img["K"], d["R"], d["t"], tm.vertices))

    # Only the box around the bodies is rendered; elsewhere the camera sees the emissive screen alone, i.e. the
    # background image itself (index 0, no position).
    roi = union_roi([b for b in boxes], W, H)
    full = lambda a, fill: paste(a, roi, W, H, fill)  # noqa: E731

    # 1) data passes: one exact ray per pixel centre; no bounces needed for first-hit passes.
    bc.setup_cycles(scene, samples=1, threads=threads, exact_pixels=True, max_bounces=0)
    bc.enable_passes(scene, object_index=True, position=True)
    arrays = {}
    bc.set_border(scene, roi, W, H)
    idx, pos = data_passes(scene, bc.render_exr(scene, out / "data.exr"))
    arrays["index"], arrays["position"] = full(idx, 0), full(pos, 0.0)
    if len(bodies) > 1:
        for k, obj in enumerate(bodies[:len(img["objects"])]):
            for o in bodies:
                o.hide_render = o is not obj
            r = union_roi([boxes[k]], W, H)
            bc.set_border(scene, r, W, H)
            idx, pos = data_passes(scene, bc.render_exr(scene, out / f"amodal_{k}.exr"))
            arrays[f"amodal_index_{k}"] = paste(idx, r, W, H, 0)
            arrays[f"amodal_position_{k}"] = paste(pos, r, W, H, 0.0)
        for o in bodies:
            o.hide_render = False
    # 2) the RGB image: many samples, a smooth pixel filter, denoised; pasted into the background image.
    bc.setup_cycles(scene, samples=int(img["rgb_samples"]), threads=threads, exact_pixels=False,
                    denoise=bool(img["denoise"]), max_bounces=int(img.get("max_bounces", 16)),
                    seed=int(img.get("seed", 0)), russian_roulette=True)
    bc.enable_passes(scene)
    bc.set_border(scene, roi, W, H)
    passes = bc.render_exr(scene, out / "rgb.exr")
    rgb = background_values(img["background"])
    x0, y0, x1, y1 = roi
    rgb[y0:y1, x0:x1] = passes["Combined"][..., :3]
    arrays["rgb"] = np.ascontiguousarray(rgb, dtype=np.float32)
    np.savez(out / "raw.npz", **arrays)
    for name in ["data.exr", "rgb.exr"] + [f"amodal_{k}.exr" for k in range(len(img["objects"]))]:
        (out / name).unlink(missing_ok=True)

    # clean up for the next image (meshes stay cached as arrays)
    for o in bodies + lights:
        data = o.data
        bpy.data.objects.remove(o, do_unlink=True)
        if isinstance(data, bpy.types.Mesh):
            for m in list(data.materials):
                if m is not None:
                    bpy.data.materials.remove(m)
            bpy.data.meshes.remove(data)
        else:
            bpy.data.lights.remove(data)
    bpy.data.objects.remove(cam, do_unlink=True)


def main(job):
    threads = int(job.get("threads") or 0)
    scene = bc.reset_scene()
    cache = {"meshes": {}}
    results = []
    for img in job["images"]:
        t0 = time.perf_counter()
        render_image(scene, img, cache, threads)
        results.append({"out_dir": img["out_dir"], "seconds": time.perf_counter() - t0})
    return {"images": results, "blender": bpy.app.version_string}


if __name__ == "__main__":
    bc.run_main(main)
