"""Shared Blender helpers (the only place besides the scripts beside it that imports bpy); the calibration screen is
in bscreen.py.

Conventions: the scene is built in metres (dataset mm / 1000); the camera sits at the world origin with identity
rotation, so an OpenCV camera point (x, y, z) is the Blender world point (x, -y, -z). Poses given as OpenCV
model-to-camera (R, t in mm) become object matrices `diag(1,-1,-1) @ [R | t/1000]`.
"""
from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import bpy
import numpy as np

# The scripts put the repository on sys.path.
from matting_render.errors import InputError
from matting_render.geometry import project, transform
from matting_render.render.devices import DEVICE_SETTINGS
from matting_render.render.normals import CREASE_DEG, emitted_warnings, read_shading_mesh

CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0])
MM = 0.001


def enable_nodes(block) -> None:
    """Give a material or world its node tree (Blender 5.0 always creates one and deprecates use_nodes)."""
    if block.node_tree is None:
        block.use_nodes = True


def run_main(main):
    """Script entry: `python SCRIPT.py job.json`; main gets the job less its result_path. Bad input ->
    {"error": {"path", "problem"}} in the result file (and `error: PATH: problem` for runs by hand), exit 2."""
    job = json.loads(Path(sys.argv[-1]).read_text())
    result_path = job.pop("result_path", None)
    try:
        result = main(job)
        # warnings (stderr) are lost when the caller runs Blender quietly: the result carries them back
        result = dict(result or {}, warnings=emitted_warnings())
    except InputError as e:
        _write_result(result_path, {"error": {"path": e.path, "problem": e.problem}})
        print(f"error: {e.path}: {e.problem}", file=sys.stderr, flush=True)
        sys.exit(2)
    except Exception:
        traceback.print_exc()
        sys.exit(1)
    _write_result(result_path, result)


def _write_result(path, result: dict) -> None:
    if path:
        Path(path).write_text(json.dumps(result))


def reset_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("World")
    scene.world = world
    enable_nodes(world)
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0, 0, 0, 1)
    bg.inputs["Strength"].default_value = 0.0
    return scene


# OpenImageDenoise settings per quality: (prefilter of the albedo/normal guides, the network's quality)
DENOISE_QUALITY = {"high": ("ACCURATE", "HIGH"), "balanced": ("ACCURATE", "BALANCED"), "fast": ("FAST", "FAST")}


def setup_cycles(scene, samples: int = 1, threads: int = 0, denoise: bool = False, exact_pixels: bool = True,
                 max_bounces: int = 32, seed: int = 0, russian_roulette: bool = False, denoise_quality: str = "high",
                 device: str = "cpu"):
    """Cycles on `device` (cpu, cuda, optix: apply_device). exact_pixels: every sample of a pixel is the ray through
    its centre (point sampling).
    russian_roulette: let Cycles end dim paths early (faster, noisier; for RGB images, not ground truth).
    denoise_quality: see DENOISE_QUALITY (fast: 1280x720 in ~0.1 s on 2 cores, high: ~6 s)."""
    scene.render.engine = "CYCLES"
    apply_device(scene, device, threads)
    c = scene.cycles
    c.samples = samples
    c.use_adaptive_sampling = False
    c.use_denoising = denoise
    c.denoising_prefilter, c.denoising_quality = DENOISE_QUALITY[denoise_quality]
    c.seed = seed
    if exact_pixels:
        # Cycles ignores the width of a BOX filter (samples spread over the whole pixel beyond the first);
        # a Gaussian of width 0.01 px keeps every sample on the pixel centre.
        c.pixel_filter_type = "GAUSSIAN"
        c.filter_width = 0.01
    else:
        c.pixel_filter_type = "BLACKMAN_HARRIS"
        c.filter_width = 1.5
    c.max_bounces = max_bounces
    c.transmission_bounces = max_bounces
    c.glossy_bounces = max_bounces
    c.transparent_max_bounces = max_bounces
    c.diffuse_bounces = 4
    c.caustics_reflective = True
    c.caustics_refractive = True
    # Ground truth: no Russian roulette, so every path runs to its end.
    c.min_light_bounces = 0 if russian_roulette else max_bounces
    c.min_transparent_bounces = 0 if russian_roulette else max_bounces
    c.blur_glossy = 0.0  # "Filter Glossy" (default 1) blurs reflections after the first bounce: biased
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.use_light_tree = True
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.render.resolution_percentage = 100


def apply_device(scene, device: str, threads: int = 0) -> None:
    """matting_render.render.devices.DEVICE_SETTINGS[device] on `scene`. A GPU is set per scene because
    read_factory_settings (reset_scene) resets Cycles' preferences; only that type's devices are enabled (no CPU
    beside them), and none found is an InputError: Cycles itself would fall back to the CPU without a word."""
    s = DEVICE_SETTINGS[device]
    c = scene.cycles
    c.tile_size = s.tile_size
    c.denoising_use_gpu = s.denoise_on_gpu
    scene.render.use_persistent_data = s.persistent_data
    scene.render.threads_mode = "FIXED" if threads else "AUTO"
    if threads:
        scene.render.threads = threads
    if s.cycles_type == "NONE":
        c.device = "CPU"
        return
    prefs = bpy.context.preferences.addons["cycles"].preferences
    try:
        prefs.compute_device_type = s.cycles_type
    except TypeError:    # not among the enum's items: this Blender build lacks the back end
        raise InputError("--device", f"{device}: this Blender has no {s.cycles_type} back end") from None
    gpus = [d for d in prefs.get_devices_for_type(s.cycles_type) if d.type == s.cycles_type]
    if not gpus:
        raise InputError("--device", f"{device}: Cycles finds no {s.cycles_type} device; use --device cpu")
    for d in prefs.devices:
        d.use = d.type == s.cycles_type
    c.device = "GPU"


def job_hardware(job: dict) -> dict:
    """The job's Cycles threads and (resolved) device, as setup_cycles' keyword arguments."""
    return {"threads": int(job["threads"]), "device": job.get("device", "cpu")}


def setup_camera(scene, K, width: int, height: int, clip_end_m: float = 100.0):
    """A camera that reproduces K exactly (pixel centres at integer (u, v), principal point included)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(K[0, 1]) > 1e-9:
        raise InputError("K", "skewed intrinsics are not supported")
    cam_data = bpy.data.cameras.new("Camera")
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.matrix_world = _identity()
    scene.render.resolution_x = int(width)
    scene.render.resolution_y = int(height)
    # Non-square pixels through the pixel aspect (width : height = fy : fx); Blender clamps values below 1, so the
    # larger focal length keeps aspect 1.
    aspect = fy / fx
    scene.render.pixel_aspect_x = 1.0 if fx >= fy else aspect
    scene.render.pixel_aspect_y = 1.0 / aspect if fx >= fy else 1.0
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = 36.0
    cam_data.lens_unit = "MILLIMETERS"
    px_aspect = scene.render.pixel_aspect_y / scene.render.pixel_aspect_x
    cam_data.lens = fx * cam_data.sensor_width / width
    cam_data.shift_x = -(cx - (width - 1) / 2.0) / width
    cam_data.shift_y = (cy - (height - 1) / 2.0) / width * px_aspect
    cam_data.clip_start = 1e-3
    cam_data.clip_end = clip_end_m
    return cam


def _identity():
    from mathutils import Matrix
    return Matrix.Identity(4)


def world_matrix(R, t_mm):
    """Rotation and translation (mm) in Blender's world axes -> object matrix_world (metres)."""
    from mathutils import Matrix
    M = np.eye(4)
    M[:3, :3] = np.asarray(R, np.float64).reshape(3, 3)
    M[:3, 3] = np.asarray(t_mm, np.float64).reshape(3) * MM
    return Matrix(M.tolist())


def pose_matrix(R, t_mm):
    """OpenCV model-to-camera (R, t in mm) -> Blender object matrix_world (metres)."""
    return world_matrix(CV_TO_BLENDER @ np.asarray(R, np.float64).reshape(3, 3),
                        CV_TO_BLENDER @ np.asarray(t_mm, np.float64).reshape(3))


def mesh_object(scene, name: str, vertices_mm, faces, normals=None, collection=None):
    """Build a Blender mesh object from arrays (mm), smooth-shaded with the given vertex normals."""
    return link_object(scene, name, mesh_data(name, vertices_mm, faces, normals), collection)


def link_object(scene, name: str, data, collection=None):
    obj = bpy.data.objects.new(name, data)
    (collection or scene.collection).objects.link(obj)
    return obj


def mesh_data(name: str, vertices_mm, faces, normals=None):
    """A Blender mesh from arrays (mm), smooth-shaded with the given vertex normals."""
    v = np.asarray(vertices_mm, np.float64) * MM
    f = np.asarray(faces, np.int64)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.astype(np.float32).ravel())
    me.loops.add(f.size)
    me.loops.foreach_set("vertex_index", f.astype(np.int32).ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", (np.arange(len(f)) * 3).astype(np.int32))
    me.polygons.foreach_set("loop_total", np.full(len(f), 3, np.int32))
    me.update(calc_edges=True)
    me.validate(clean_customdata=False)
    me.shade_smooth()
    if normals is not None:
        me.normals_split_custom_set_from_vertices([tuple(n) for n in np.asarray(normals, np.float64)])
    return me


def import_mesh(scene, path, name: str = "object", collection=None, crease_deg: float = CREASE_DEG):
    """PLY/OBJ in mm -> (object, ShadingMesh): the split vertices and shading normals of
    matting_render.render.normals.read_shading_mesh (Mitsuba gets the same arrays) as custom normals."""
    mesh = read_shading_mesh(path, crease_deg)
    return mesh_object(scene, name, mesh.vertices, mesh.faces, mesh.normals, collection), mesh


def object_attribute(nt, name: str):
    """A shader input read from the object's custom property `name`: switching it per render re-syncs one
    object instead of recompiling shaders (set with `set_switch`)."""
    node = nt.nodes.new("ShaderNodeAttribute")
    node.attribute_type = "OBJECT"
    node.attribute_name = name
    return node.outputs["Fac"]


def set_switch(obj, name: str, value: float):
    if obj.get(name) == float(value):   # an update re-syncs the object
        return
    obj[name] = float(value)
    obj.update_tag()


def set_hidden(obj, hidden: bool) -> None:
    if obj.hide_render != hidden:
        obj.hide_render = hidden


def calibration_glass(name: str, ior: float, roughness: float = 0.0, glass_bsdf: bool = False):
    """One material for every calibration frame, switched by an object property (see `set_switch`):
    mr_glass = 0: refraction only, weight 1 (one exact path per pixel centre, for the codes), or with mr_fresnel = 1
    weight 1 - Fresnel per interface (the principal path's share of rho);
    mr_glass = 1: Glass BSDF (Fresnel-weighted random choice of reflection or refraction per sample, for rho).
    glass_bsdf=True uses a Glass BSDF for the codes too (the published recipe).

    The Fresnel node reads the raw shading normal; the Glass BSDF tilts it where the mirror direction would dip
    under the true surface. Measured: no difference on the analytic sphere nor on an 80-face smooth icosphere
    (docs/RENDERING.md, "rho")."""
    mat = bpy.data.materials.new(name)
    enable_nodes(mat)
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    refr = _dielectric(nt, "ShaderNodeBsdfGlass" if glass_bsdf else "ShaderNodeBsdfRefraction", ior, roughness)
    if not glass_bsdf:
        # mr_fresnel = 1: the refraction weighted by 1 - Fresnel (this interface's transmittance), so that the
        # exact path's throughput is the principal path's share of rho
        fresnel = nt.nodes.new("ShaderNodeFresnel")
        fresnel.inputs["IOR"].default_value = ior
        on = math_node(nt, "MULTIPLY", fresnel.outputs["Fac"], object_attribute(nt, "mr_fresnel"))
        nt.links.new(math_node(nt, "SUBTRACT", 1.0, on), refr.inputs["Color"])
    glass = _dielectric(nt, "ShaderNodeBsdfGlass", ior, roughness)
    mix = nt.nodes.new("ShaderNodeMixShader")
    nt.links.new(object_attribute(nt, "mr_glass"), mix.inputs["Fac"])
    nt.links.new(refr.outputs["BSDF"], mix.inputs[1])
    nt.links.new(glass.outputs["BSDF"], mix.inputs[2])
    nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
    return mat


def math_node(nt, operation: str, a, b):
    """A Math node's output for inputs a and b (sockets or numbers)."""
    node = nt.nodes.new("ShaderNodeMath")
    node.operation = operation
    for socket, value in zip(node.inputs, (a, b)):
        if isinstance(value, (int, float)):
            socket.default_value = float(value)
        else:
            nt.links.new(value, socket)
    return node.outputs["Value"]


def glass_material(name: str, ior: float, roughness: float = 0.0):
    """Glass BSDF (for RGB renders)."""
    mat = bpy.data.materials.new(name)
    enable_nodes(mat)
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    node = _dielectric(nt, "ShaderNodeBsdfGlass", ior, roughness)
    nt.links.new(node.outputs["BSDF"], out.inputs["Surface"])
    return mat


def _dielectric(nt, node_type: str, ior: float, roughness: float):
    node = nt.nodes.new(node_type)
    node.distribution = "GGX"  # roughness 0 is a perfect (singular) interface in Cycles
    node.inputs["Color"].default_value = (1, 1, 1, 1)
    node.inputs["Roughness"].default_value = roughness
    node.inputs["IOR"].default_value = ior
    return node


def set_material(obj, mat):
    obj.data.materials.clear()
    obj.data.materials.append(mat)


def image_from_array(name: str, rgb: np.ndarray, float_buffer: bool = False):
    """HxWx3 array (top row first, values 0..1) -> Blender image (bottom-up buffer), Non-Color. Cycles reads the
    generated image's buffer itself; packing it (a PNG encode) cost 0.1 s per 1280x720 background."""
    h, w = rgb.shape[:2]
    img = bpy.data.images.new(name, width=w, height=h, alpha=False, float_buffer=float_buffer)
    img.colorspace_settings.name = "Non-Color"
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb[::-1]
    img.pixels.foreach_set(rgba.ravel())
    return img


def set_border(scene, roi, width: int, height: int):
    """Render only roi = (x0, y0, x1, y1) (pixel columns x0..x1-1, rows y0..y1-1, top-left origin), cropped."""
    if roi is None:
        scene.render.use_border = False
        return
    x0, y0, x1, y1 = roi
    scene.render.use_border = True
    scene.render.use_crop_to_border = True
    # Blender turns the fractions back into pixels in float32; a quarter-pixel nudge makes both flooring and
    # rounding land on the intended pixel edge (x0 / W * W can come out as x0 - 1e-6).
    def frac(px, n):
        return min(1.0, (px + 0.25) / n) if px < n else 1.0
    scene.render.border_min_x = frac(x0, width)
    scene.render.border_max_x = frac(x1, width)
    scene.render.border_min_y = frac(height - y1, height)
    scene.render.border_max_y = frac(height - y0, height)


def enable_passes(scene, object_index=False, z=False, position=False):
    vl = scene.view_layers[0]
    vl.use_pass_combined = True
    vl.use_pass_object_index = object_index
    vl.use_pass_z = z
    vl.use_pass_position = position


def render_exr(scene, path) -> dict:
    """Render to a multilayer float32 EXR and read it back as {pass: HxW(xC) array}, rows top-down."""
    import OpenEXR
    s = scene.render.image_settings
    s.media_type = "MULTI_LAYER_IMAGE"  # Blender 5: multilayer formats are listed only under this media type
    s.file_format = "OPEN_EXR_MULTILAYER"
    s.color_depth = "32"
    s.exr_codec = "NONE"
    s.use_exr_interleave = True  # single-part file: multi-part headers clash on non-square pixel aspect
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    expect = _border_shape(scene)
    with OpenEXR.File(str(path), separate_channels=True) as f:  # Blender 5 writes one part per pass
        chans = {k: np.asarray(c.pixels, np.float32) for part in f.parts for k, c in part.channels.items()}
    passes = split_passes(chans)
    got = next(iter(passes.values())).shape[:2]
    if got != expect:
        raise RuntimeError(f"Blender rendered {got[1]}x{got[0]} px, expected the border's {expect[1]}x{expect[0]}")
    return passes


def _border_shape(scene):
    r = scene.render
    W, H = r.resolution_x, r.resolution_y
    if not (r.use_border and r.use_crop_to_border):
        return (H, W)
    x0, x1 = int(r.border_min_x * W + 0.5), int(r.border_max_x * W + 0.5)
    y0, y1 = int(r.border_min_y * H + 0.5), int(r.border_max_y * H + 0.5)
    return (y1 - y0, x1 - x0)


def split_passes(chans: dict) -> dict:
    """'ViewLayer.Combined.R' ... -> {'Combined': HxWx4, 'Object Index': HxW, 'Depth': HxW, 'Position': HxWx3}."""
    groups: dict = {}
    for k, a in chans.items():
        parts = k.split(".")
        pass_name = parts[-2] if len(parts) >= 2 else "Combined"
        groups.setdefault(pass_name, {})[parts[-1]] = a
    out = {}
    for name, ch in groups.items():
        order = [c for c in "RGBA" if c in ch] or [c for c in "XYZ" if c in ch] or sorted(ch)
        if len(order) == 1 or set(ch) == {"V"}:
            out[name] = ch[order[0]]
        else:
            out[name] = np.stack([ch[c] for c in order], -1)
    return out


def project_vertices(K, R, t_mm, vertices_mm):
    """OpenCV projection of model vertices: (N, 2) pixels and (N,) camera depths (mm)."""
    X = transform(vertices_mm, R, t_mm)
    return project(K, X), X[:, 2]
