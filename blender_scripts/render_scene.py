"""Per-image dataset renders inside Blender (run by matting_render.dataset.writer as a subprocess).

Job: {"images": [SceneImage as dict, ...], "threads": N, "device": D}, each image rebuilt into a
`matting_render.render.jobs.SceneImage`; per image it writes `out_dir/raw.npz` with
  rgb       HxWx3 float32, linear: the glass objects (Glass BSDF) and distractors in front of the background
            screen, random point lights and world colour, `rgb_samples` samples, optional denoising;
  index     HxW int16: object pass index of the first surface hit (0 screen / nothing, k+1 instance k,
            1000+j distractor j), one exact ray per pixel centre;
  position  HxWx3 float32: OpenCV camera coordinates (mm) of that first hit (Position pass);
  and, when the image has more than one body (or a table), amodal_index_k / amodal_position_k per instance k
  (rendered with every other body and the table hidden). With a single body the full-scene passes are the amodal
  ones.
A tabletop image (`SceneImage.tabletop`, docs/SCENES.md) has no screen: a textured table (index 2000), Cycles'
sky with its zenith along the table's up and area lights; every pass covers the whole frame.
The background screen is the Gray-code calibration screen (bscreen.Screen) in photo mode, so pixel
(u, v) of the background image is what the camera sees at (u, v) without the objects, exactly as in the matte.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bcommon as bc  # noqa: E402
import blooks  # noqa: E402
import bpy  # noqa: E402
import bscreen  # noqa: E402
import numpy as np  # noqa: E402

from matting_render.matte.graycode import CodeSpace  # noqa: E402
from matting_render.render.jobs import SceneImage, from_dict  # noqa: E402
from matting_render.render.normals import read_shading_mesh, shading_mesh  # noqa: E402
from matting_render.scenes.records import distractor_mesh  # noqa: E402

DISTRACTOR_INDEX = 1000


def pbr_material(name, color, roughness: float = 0.6, metallic: float = 0.0):
    mat = bpy.data.materials.new(name)
    bc.enable_nodes(mat)
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    return mat


def set_world(scene, color, strength):
    nt = scene.world.node_tree
    bg = nt.nodes["Background"]
    for link in list(bg.inputs["Color"].links):    # a tabletop image's sky
        nt.links.remove(link)
    bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = float(strength)


def add_lights(scene, lights):
    objs = []
    for i, L in enumerate(lights):
        data = bpy.data.lights.new(f"light_{i}", type="POINT")
        data.energy = L.power_w
        data.color = tuple(L.color)
        data.shadow_soft_size = 0.05   # 5 cm spheres: visible in the glass as highlights
        o = bpy.data.objects.new(f"light_{i}", data)
        x, y, z = np.asarray(L.position, np.float64) * bc.MM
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


def show_background(scene, img: SceneImage, cache):
    """The background image on the (cached) screen, the world colour and the image's lights; returns the lights."""
    screen = cache.get("screen") or bscreen.Screen(scene)
    cache["screen"] = screen
    bc.set_hidden(screen.obj, False)     # a tabletop image of the chunk hid it
    screen.obj.pass_index = 0
    cs = CodeSpace(img.width, img.height, 1, img.margin)
    screen.place(img.K, cs, img.screen_depth)
    screen.show_photo(img.background, img.width, img.height)
    set_world(scene, img.world_color, img.world_strength)
    return add_lights(scene, img.lights)


TABLE_INDEX = 2000


def show_tabletop(scene, img: SceneImage, cache):
    """The table (pass index TABLE_INDEX), a sky oriented by the table's up and the area lights; returns the
    objects to remove after the image. The calibration screen is hidden."""
    tab = img.tabletop
    if "screen" in cache:
        bc.set_hidden(cache["screen"].obj, True)
    h = tab.half_mm
    V = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float64)
    table = bc.mesh_object(scene, "table", V, np.array([[0, 1, 2], [0, 2, 3]]))
    table.matrix_world = bc.pose_matrix(tab.R, tab.t)
    table.pass_index = TABLE_INDEX
    bc.set_material(table, blooks.look_material("table", tab.table_look) if tab.table_look else table_material(tab))
    walls = add_walls(scene, tab) if tab.walls else []
    floor = [blooks.add_floor(scene, tab, TABLE_INDEX)] if tab.floor else []
    set_sky(scene, tab)
    lights = [area_light(scene, tab, i, L) for i, L in enumerate(tab.area_lights)]
    return [table] + walls + floor + lights


def add_walls(scene, tab):
    """Walls along the table's edges, as high as the table is half wide, facing its centre: only those the camera
    stands inside of (a wall between the camera and the table would hide it). Each is a quad in its own plane
    (x along it, y up), so that a look's photo lies on the wall."""
    h = tab.half_mm
    R, t = np.asarray(tab.R, np.float64), np.asarray(tab.t, np.float64)
    eye = -R.T @ t                                    # the camera in the table frame
    walls = []
    mat = blooks.look_material("wall", tab.wall_look) if tab.wall_look else pbr_material("wall", tab.wall_color, 0.8)
    V = np.array([[-h, 0.0, 0.0], [h, 0.0, 0.0], [h, h, 0.0], [-h, h, 0.0]])   # half its width, its height
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            if sign * eye[axis] >= h:
                continue
            c = np.eye(3)[axis] * sign * h            # the middle of its foot
            along, up = np.eye(3)[1 - axis], np.array([0.0, 0.0, 1.0])
            if np.dot(np.cross(along, up), -c) < 0:   # its front (the quad's normal) faces the table's centre
                along = -along
            R_wall = np.stack([along, up, np.cross(along, up)], 1)     # wall frame -> table frame
            wall = bc.mesh_object(scene, f"wall_{len(walls)}", V, np.array([[0, 1, 2], [0, 2, 3]]))
            wall.matrix_world = bc.pose_matrix(R @ R_wall, R @ c + t)
            wall.pass_index = TABLE_INDEX
            wall.visible_shadow = False               # a room's walls, not a box that shades the table from the sun
            bc.set_material(wall, mat)
            walls.append(wall)
    return walls


def table_material(tab):
    """Principled BSDF, a noise texture mixing the table's two colours, its roughness."""
    mat = bpy.data.materials.new("table")
    bc.enable_nodes(mat)
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = tab.roughness
    coord = nt.nodes.new("ShaderNodeTexCoord")
    if tab.texture:        # the photo, every texture_tile_mm (mirrored), turned about the table's up
        mapping = nt.nodes.new("ShaderNodeMapping")
        mapping.inputs["Scale"].default_value = (1.0 / (tab.texture_tile_mm * bc.MM),) * 3
        mapping.inputs["Rotation"].default_value = (0.0, 0.0, np.radians(tab.texture_rotation_deg))
        image = nt.nodes.new("ShaderNodeTexImage")
        image.image = bpy.data.images.load(tab.texture, check_existing=True)
        image.extension = "MIRROR"      # a photo repeated by mirroring has no seams
        nt.links.new(coord.outputs["Object"], mapping.inputs["Vector"])
        nt.links.new(mapping.outputs["Vector"], image.inputs["Vector"])
        nt.links.new(image.outputs["Color"], bsdf.inputs["Base Color"])
        return mat
    noise = nt.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = tab.texture_cells_per_m
    nt.links.new(coord.outputs["Object"], noise.inputs["Vector"])
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    for el, c in zip(ramp.color_ramp.elements, tab.colors, strict=True):
        el.color = (*c, 1.0)
    nt.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    nt.links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def _table_to_blender(tab) -> np.ndarray:
    """Rotation of table-frame directions into Blender world directions."""
    return bc.CV_TO_BLENDER @ np.asarray(tab.R, np.float64).reshape(3, 3)


def set_sky(scene, tab):
    """The environment in the table's frame (its up the zenith): the HDRI turned by hdri_rotation_deg about the
    up, else Cycles' physical sky (multiple scattering)."""
    from mathutils import Matrix

    nt = scene.world.node_tree
    for n in [n for n in nt.nodes if n.bl_idname in ("ShaderNodeTexSky", "ShaderNodeTexEnvironment",
                                                     "ShaderNodeMapping", "ShaderNodeTexCoord")]:
        nt.nodes.remove(n)
    if tab.hdri:
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(tab.hdri, check_existing=True)
        a = np.radians(tab.hdri_rotation_deg)
        spin = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        to_env, strength = spin.T @ _table_to_blender(tab).T, tab.hdri_strength
    else:
        env = nt.nodes.new("ShaderNodeTexSky")
        env.sky_type = "MULTIPLE_SCATTERING"
        env.sun_elevation = np.radians(tab.sun_elevation_deg)
        env.sun_rotation = np.radians(tab.sun_azimuth_deg)
        to_env, strength = _table_to_blender(tab).T, tab.sky_strength
    coord = nt.nodes.new("ShaderNodeTexCoord")
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.vector_type = "VECTOR"
    mapping.inputs["Rotation"].default_value = Matrix(to_env.tolist()).to_euler("XYZ")
    nt.links.new(coord.outputs["Generated"], mapping.inputs[0])      # Vector
    nt.links.new(mapping.outputs[0], env.inputs[0])
    bg = nt.nodes["Background"]
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    bg.inputs["Strength"].default_value = float(strength)


def area_light(scene, tab, i: int, L):
    """A square area light at L.position (table frame), facing the table's centre."""
    data = bpy.data.lights.new(f"area_{i}", type="AREA")
    data.energy = L.power_w
    data.color = tuple(L.color)
    data.size = L.size_mm * bc.MM
    o = bpy.data.objects.new(f"area_{i}", data)
    p = np.asarray(L.position, np.float64)
    z = p / np.linalg.norm(p)                     # the light's local +z points away from the centre
    x = np.cross([0.0, 0.0, 1.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    R_table = np.stack([x, np.cross(z, x), z], 1)
    R_ct = np.asarray(tab.R, np.float64)
    o.matrix_world = bc.pose_matrix(R_ct @ R_table, R_ct @ p + np.asarray(tab.t))
    scene.collection.objects.link(o)
    return o


def add_bodies(scene, img: SceneImage, cache):
    """Glass instances (pass index k+1), then distractors; (objects, their projected boxes)."""
    bodies, boxes = [], []
    for k, inst in enumerate(img.objects):
        tm = read_shading_mesh(inst.mesh_path, inst.crease_deg)   # the matte's surface (cached per file)
        key = ("glass", inst.mesh_path, inst.crease_deg, inst.ior)
        if key not in cache:    # the mesh and its glass, kept for the chunk's later images (remove_objects)
            me = bc.mesh_data(f"glass_{len(cache)}", tm.vertices, tm.faces, tm.normals)
            me.materials.append(bc.glass_material(f"glass_{len(cache)}", inst.ior))
            cache[key] = me
        obj = bc.link_object(scene, f"inst_{k}", cache[key])
        obj.matrix_world = bc.pose_matrix(inst.R, inst.t)
        obj.pass_index = k + 1
        bodies.append(obj)
        boxes.append(project_box(img.K, inst.R, inst.t, tm.vertices))
    for j, d in enumerate(img.distractors):
        tm = distractor_mesh(d)
        if d.kind == "mesh":     # smooth within 30 deg creases, as the glass (matting_render.render.normals)
            sm = shading_mesh(tm.vertices, tm.faces)
            obj = bc.mesh_object(scene, f"distractor_{j}", sm.vertices, sm.faces, sm.normals)
        else:
            obj = bc.mesh_object(scene, f"distractor_{j}", tm.vertices, tm.faces)
            obj.data.shade_flat()
        bc.set_material(obj, pbr_material(f"distractor_{j}", d.color, d.roughness, d.metallic))
        obj.matrix_world = bc.pose_matrix(d.R, d.t)
        obj.pass_index = DISTRACTOR_INDEX + j
        bodies.append(obj)
        boxes.append(project_box(img.K, d.R, d.t, tm.vertices))
    return bodies, boxes


def render_data(scene, img: SceneImage, bodies, boxes, roi, out: Path, hw: dict, hide_for_amodal=()) -> dict:
    """index / position of the whole scene and, with several bodies or a table (`hide_for_amodal`), of each
    instance alone (amodal)."""
    W, H = img.width, img.height
    # One exact ray per pixel centre; first-hit passes need no bounces.
    bc.setup_cycles(scene, samples=1, exact_pixels=True, max_bounces=0, **hw)
    bc.enable_passes(scene, object_index=True, position=True)
    bc.set_border(scene, roi, W, H)
    idx, pos = data_passes(scene, bc.render_exr(scene, out / "data.exr"))
    arrays = {"index": paste(idx, roi, W, H, 0), "position": paste(pos, roi, W, H, 0.0)}
    if len(bodies) > 1 or hide_for_amodal:
        for k, obj in enumerate(bodies[:len(img.objects)]):
            for o in list(bodies) + list(hide_for_amodal):
                o.hide_render = o is not obj
            r = union_roi([boxes[k]], W, H)
            bc.set_border(scene, r, W, H)
            idx, pos = data_passes(scene, bc.render_exr(scene, out / f"amodal_{k}.exr"))
            arrays[f"amodal_index_{k}"] = paste(idx, r, W, H, 0)
            arrays[f"amodal_position_{k}"] = paste(pos, r, W, H, 0.0)
        for o in list(bodies) + list(hide_for_amodal):
            o.hide_render = False
    return arrays


def render_rgb(scene, img: SceneImage, roi, out: Path, hw: dict) -> np.ndarray:
    """Many samples, a smooth pixel filter, denoised; the ROI pasted into the background image."""
    bc.setup_cycles(scene, samples=img.rgb_samples, exact_pixels=False, denoise=img.denoise,
                    max_bounces=img.max_bounces, seed=img.seed, russian_roulette=True,
                    denoise_quality=img.denoise_quality, **hw)
    # The light tree pays off for many lights and emissive meshes (the screen); a table's few area lights and
    # sky render 30 % faster without it
    scene.cycles.use_light_tree = img.tabletop is None
    bc.enable_passes(scene)
    bc.set_border(scene, roi, img.width, img.height)
    passes = bc.render_exr(scene, out / "rgb.exr")
    if img.tabletop:
        return np.ascontiguousarray(passes["Combined"][..., :3], dtype=np.float32)
    rgb = background_values(img.background)
    x0, y0, x1, y1 = roi
    rgb[y0:y1, x0:x1] = passes["Combined"][..., :3]
    return np.ascontiguousarray(rgb, dtype=np.float32)


def remove_objects(objects, keep=()) -> None:
    """Delete objects with their mesh (and its materials) or light data, except the data in `keep`."""
    for o in objects:
        data = o.data
        bpy.data.objects.remove(o, do_unlink=True)
        if any(data == k for k in keep):
            continue
        if isinstance(data, bpy.types.Mesh):
            for m in list(data.materials):
                if m is not None:
                    bpy.data.materials.remove(m)
            bpy.data.meshes.remove(data)
        else:
            bpy.data.lights.remove(data)


def render_image(scene, img: SceneImage, cache, hw: dict) -> dict:
    """Renders one image into out_dir/raw.npz; returns the seconds per stage (background, bodies, passes, rgb,
    write)."""
    clock = [time.perf_counter()]

    def lap():
        clock.append(time.perf_counter())
        return clock[-1] - clock[-2]

    out = Path(img.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cam = bc.setup_camera(scene, img.K, img.width, img.height)
    lights = show_tabletop(scene, img, cache) if img.tabletop else show_background(scene, img, cache)
    stage_s = {"background": lap()}
    bodies, boxes = add_bodies(scene, img, cache)
    # Only the box around the bodies is rendered; elsewhere the camera sees the emissive screen alone, i.e. the
    # background image itself (index 0, no position). A tabletop image is rendered whole.
    roi = [0, 0, img.width, img.height] if img.tabletop else union_roi(boxes, img.width, img.height)
    stage_s["bodies"] = lap()
    arrays = render_data(scene, img, bodies, boxes, roi, out, hw, hide_for_amodal=lights[:1]
                         if img.tabletop else [])
    stage_s["passes"] = lap()
    arrays["rgb"] = render_rgb(scene, img, roi, out, hw)
    stage_s["rgb"] = lap()
    np.savez(out / "raw.npz", **arrays)
    for name in ["data.exr", "rgb.exr"] + [f"amodal_{k}.exr" for k in range(len(img.objects))]:
        (out / name).unlink(missing_ok=True)
    remove_objects(bodies + lights, keep=[v for k, v in cache.items() if k[0] == "glass"])
    bpy.data.objects.remove(cam, do_unlink=True)
    stage_s["write"] = lap()
    return stage_s


def main(job):
    images = [from_dict(SceneImage, d, f"images[{i}]") for i, d in enumerate(job["images"])]  # all checked first
    hw = bc.job_hardware(job)   # Cycles threads and device
    scene = bc.reset_scene()
    cache = {}
    results = []
    for img in images:
        t0 = time.perf_counter()
        stage_s = render_image(scene, img, cache, hw)
        results.append({"out_dir": img.out_dir, "seconds": time.perf_counter() - t0, "stage_s": stage_s})
    return {"images": results, "blender": bpy.app.version_string}


if __name__ == "__main__":
    bc.run_main(main)
