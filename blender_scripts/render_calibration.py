"""Gray-code calibration renders inside Blender (run by matting_render.render as a subprocess).

Job: {"views": [MatteView as dict, ...], "threads": N}. Per view it writes a frame folder (docs/FORMATS.md):
code frames rendered with a refraction-only BSDF at 1 sample (one exact ray per pixel centre), white and black
frames, the silhouette from the object-index pass, and the rho frame: a Glass BSDF in front of a white screen at
many samples. The scene is built once; per frame only the screen's texture images are swapped.

The screen shows a pattern through two 1-D textures (one texel row for x patterns, one texel column for y
patterns) added together: a packed frame may hold x and y patterns in different channels.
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
from matting_render.graycode import CodeSpace, frame_plan, manifest, pattern_1d  # noqa: E402
from matting_render.io import read_image, to_unit_float, write_gray_exr, write_json  # noqa: E402


class Screen:
    """An emission plane at camera depth Z, textured as the code space; colour = xtex + ytex."""

    def __init__(self, scene):
        me = bpy.data.meshes.new("screen")
        me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
        uv = me.uv_layers.new(name="UVMap")
        for loop, (a, b) in zip(me.loops, [(0, 0), (1, 0), (1, 1), (0, 1)]):
            uv.data[loop.index].uv = (a, b)
        self.obj = bpy.data.objects.new("screen", me)
        scene.collection.objects.link(self.obj)
        mat = bpy.data.materials.new("screen")
        bc.enable_nodes(mat)
        nt = mat.node_tree
        nt.nodes.clear()
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        em = nt.nodes.new("ShaderNodeEmission")
        em.inputs["Strength"].default_value = 1.0
        add = nt.nodes.new("ShaderNodeVectorMath")
        add.operation = "ADD"
        self.tex = {}
        for i, axis in enumerate("xy"):
            t = nt.nodes.new("ShaderNodeTexImage")
            t.interpolation = "Closest"
            t.extension = "EXTEND"
            nt.links.new(t.outputs["Color"], add.inputs[i])
            self.tex[axis] = t
        # Photo mode: one image mapped so that its pixel (u, v) is seen at (u, v) without the object.
        self.mapping = nt.nodes.new("ShaderNodeMapping")
        coord = nt.nodes.new("ShaderNodeTexCoord")
        nt.links.new(coord.outputs["UV"], self.mapping.inputs["Vector"])
        self.photo = nt.nodes.new("ShaderNodeTexImage")
        self.photo.interpolation = "Linear"
        self.photo.extension = "EXTEND"
        nt.links.new(self.mapping.outputs["Vector"], self.photo.inputs["Vector"])
        self.mix_out = em.inputs["Color"]
        self.nt, self.add = nt, add
        nt.links.new(add.outputs["Vector"], em.inputs["Color"])
        nt.links.new(em.outputs["Emission"], out.inputs["Surface"])
        self.obj.data.materials.append(mat)
        self.images: dict = {}

    def place(self, K, cs: CodeSpace, depth_mm: float):
        """Put the plane at camera depth `depth_mm`, spanning the code space's extent in image pixels."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        z = depth_mm * bc.MM
        (u0, u1), (v0, v1) = cs.extent("x"), cs.extent("y")
        X0, X1 = (u0 - cx) * z / fx, (u1 - cx) * z / fx
        Y0, Y1 = (v0 - cy) * z / fy, (v1 - cy) * z / fy      # OpenCV y (down): v0 is the top edge
        me = self.obj.data
        # Blender world = (X, -Y, -Z); UV (0, 0) at the bottom-left, i.e. OpenCV (X0, Y1).
        corners = [(X0, -Y1, -z), (X1, -Y1, -z), (X1, -Y0, -z), (X0, -Y0, -z)]
        me.vertices.foreach_set("co", np.asarray(corners, np.float32).ravel())
        me.update()
        self.cs = cs

    def _image(self, key, make):
        """Cached Blender image; `make()` builds its array only the first time a key is seen."""
        img = self.images.get(key)
        if img is None:
            img = bc.image_from_array(f"pat_{len(self.images)}", make())
            self.images[key] = img
        return img

    def show_frame(self, frame, packed: bool):
        """frame: list of (axis, bit, inverse) patterns, one per channel (packed) or one in all channels."""
        self._link(self.add.outputs["Vector"])
        cs = self.cs

        def texels(axis):  # one texel row (x) or column (y); channels of the other axis stay 0
            n = cs.cols if axis == "x" else cs.rows
            arr = np.zeros((n, 3), np.float32)
            for ch, pat in enumerate(frame):
                if pat[0] == axis:
                    arr[:, [ch] if packed else [0, 1, 2]] = pattern_1d(cs, tuple(pat))[:, None]
            return arr[None] if axis == "x" else arr[:, None]

        key = tuple(map(tuple, frame)) + (packed, cs)
        for axis in "xy":
            self.tex[axis].image = self._image((axis,) + key, lambda a=axis: texels(a))

    def show_level(self, value: float):
        cs = self.cs
        self._link(self.add.outputs["Vector"])
        self.tex["x"].image = self._image(("lvl", value, cs.cols), lambda: np.full((1, cs.cols, 3), value, np.float32))
        self.tex["y"].image = self._image(("lvl", 0.0, cs.rows, "y"), lambda: np.zeros((cs.rows, 1, 3), np.float32))

    def show_photo(self, path: str, width: int, height: int):
        """Map image pixel centres (i + 0.5) / W so that the camera sees pixel (u, v) at (u, v)."""
        rgb = to_unit_float(read_image(path))
        if rgb.ndim == 2:
            rgb = np.repeat(rgb[..., None], 3, -1)
        if rgb.shape[:2] != (height, width):
            raise bc.InputError(path, f"image is {rgb.shape[1]}x{rgb.shape[0]}, the view is {width}x{height}")
        self.photo.image = self._image(("photo", path), lambda: rgb.astype(np.float32))
        (u0, u1), (v0, v1) = self.cs.extent("x"), self.cs.extent("y")
        # UV (s, t) -> image uv: u = u0 + s (u1 - u0); img_s = (u + 0.5) / W; t runs bottom-up.
        m = self.mapping.inputs
        m["Scale"].default_value = ((u1 - u0) / width, (v1 - v0) / height, 1)
        m["Location"].default_value = ((u0 + 0.5) / width, 1 - (v1 + 0.5) / height, 0)
        self._link(self.photo.outputs["Color"])

    def _link(self, socket):
        self.nt.links.new(socket, self.mix_out)


def roi_of(view, verts_mm) -> list[int]:
    W, H = view["width"], view["height"]
    if view.get("full_frame"):
        return [0, 0, W, H]
    uv, z = bc.project_vertices(view["K"], view["R"], view["t"], verts_mm)
    if (z <= 0).any():
        raise bc.InputError(view["mesh_path"], "the posed mesh is not entirely in front of the camera")
    m = view.get("roi_margin", 4)
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - m, 0, W))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + m + 1, 0, W))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - m, 0, H))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + m + 1, 0, H))
    return [x0, y0, x1, y1]


def main(job):
    threads = int(job.get("threads") or 0)
    scene = bc.reset_scene()
    bc.setup_cycles(scene, samples=1, threads=threads)
    bc.enable_passes(scene, object_index=True)
    screen = Screen(scene)
    cam = None
    meshes: dict = {}
    materials: dict = {}
    results = []
    for view in job["views"]:
        t0 = time.perf_counter()
        W, H = int(view["width"]), int(view["height"])
        if cam is not None:
            bpy.data.objects.remove(cam, do_unlink=True)
        cam = bc.setup_camera(scene, view["K"], W, H)
        for o in meshes.values():
            o[0].hide_render = True
        key = view["mesh_path"]
        if key not in meshes:
            obj, tm = bc.import_mesh(scene, key, name=f"object_{len(meshes)}")
            obj.pass_index = 1
            meshes[key] = (obj, tm)
        obj, tm = meshes[key]
        obj.hide_render = False
        obj.matrix_world = bc.pose_matrix(view["R"], view["t"])
        mat_key = (float(view["ior"]), float(view.get("roughness", 0.0)), view.get("code_bsdf", "refraction"))
        if mat_key not in materials:
            materials[mat_key] = bc.calibration_glass(f"calib_{len(materials)}", mat_key[0], mat_key[1],
                                                      glass_bsdf=mat_key[2] == "glass")
        if not obj.data.materials or obj.data.materials[0] != materials[mat_key]:
            bc.set_material(obj, materials[mat_key])
        for attr in ("max_bounces", "transmission_bounces", "glossy_bounces", "transparent_max_bounces",
                     "min_light_bounces", "min_transparent_bounces"):
            setattr(scene.cycles, attr, int(view.get("max_bounces", 32)))
        cs = CodeSpace(W, H, int(view["subpixel"]), int(view["margin"]), view.get("code_kind", "gray"))
        inverse = bool(view.get("inverse", True))
        screen.place(view["K"], cs, float(view["screen_depth"]))
        roi = roi_of(view, np.asarray(tm.vertices))
        bc.set_border(scene, None if roi == [0, 0, W, H] else roi, W, H)
        out = Path(view["out_dir"])
        out.mkdir(parents=True, exist_ok=True)
        packed = bool(view["packed"])
        renders = 0

        def render(name):
            nonlocal renders
            renders += 1
            return bc.render_exr(scene, out / name)

        bc.set_switch(obj, "mr_glass", 0.0)
        scene.cycles.samples = int(view.get("code_samples", 1))
        for i, frame in enumerate(frame_plan(cs, packed, inverse)):
            screen.show_frame(frame, packed)
            render(f"code_{i:03d}.exr")
        screen.show_level(0.0)
        render("black.exr")
        screen.show_level(1.0)
        passes = render("white.exr")
        write_gray_exr(out / "mask.exr", (passes["Object Index"] > 0.5).astype(np.float32))
        # rho: the Glass BSDF in front of the white screen, many samples (the only stochastic frame).
        bc.set_switch(obj, "mr_glass", 1.0)
        scene.cycles.samples = int(view["rho_samples"])
        render("rho.exr")
        extra = {}
        for j, photo in enumerate(view.get("extra", {}).get("screen_images", [])):
            screen.show_photo(photo, W, H)
            render(f"screen_{j:03d}.exr")
            extra.setdefault("screen_images", []).append({"image": photo, "file": f"screen_{j:03d}.exr"})
        man = manifest(cs, packed, "exr", roi=roi, inverse=inverse, rho="rho.exr", rho_reference=None, mask="mask.exr",
                       renderer={"engine": "CYCLES", "blender": bpy.app.version_string, "code_samples":
                                 int(view.get("code_samples", 1)),
                                 "rho_samples": int(view["rho_samples"]), "bsdf_code": view.get("code_bsdf",
                                 "refraction"), "bsdf_rho": "glass", "ior": float(view["ior"]),
                                 "screen_depth_mm": float(view["screen_depth"]), "pixel_filter": "gaussian 0.01 (pixel centre)"},
                       **extra)
        write_json(out / "manifest.json", man)
        results.append({"out_dir": str(out), "renders": renders, "seconds": time.perf_counter() - t0, "roi": roi})
    return {"views": results}


if __name__ == "__main__":
    bc.run_main(main)
