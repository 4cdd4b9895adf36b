"""The calibration screen inside Blender: `Screen`, an emission plane textured as the code space (the
backgrounds of render_scene are shown on it too), and `ScreenStack`, every frame of a view as see-through layers
in one render. Imported by render_calibration.py and render_scene.py, which put this folder on sys.path."""
from __future__ import annotations

import bcommon as bc
import bpy
import numpy as np

from matting_render.errors import InputError
from matting_render.io import read_image, to_unit_float
from matting_render.matte.graycode import CodeSpace, pattern_1d


class Screen:
    """An emission plane at camera depth Z, textured as the code space; colour = xtex + ytex.

    layer=True: one layer of a `ScreenStack`: the plane also lets light through (Transparent BSDF) unless its
    object property mr_opaque is 1, and its emission goes to the light group named like the object."""

    def __init__(self, scene, name: str = "screen", layer: bool = False):
        me = bpy.data.meshes.new(name)
        me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
        uv = me.uv_layers.new(name="UVMap")
        for loop, (a, b) in zip(me.loops, [(0, 0), (1, 0), (1, 1), (0, 1)], strict=True):
            uv.data[loop.index].uv = (a, b)
        self.obj = bpy.data.objects.new(name, me)
        scene.collection.objects.link(self.obj)
        mat = bpy.data.materials.new(name)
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
        surface = em.outputs["Emission"]
        if layer:
            # mr_remainder = 1: emit only into paths with a reflection somewhere (glossy depth > 0), the part of
            # rho that the principal (all-refraction) path leaves
            # in the red channel only; green and blue keep every path
            reflected = bc.math_node(nt, "GREATER_THAN", nt.nodes.new("ShaderNodeLightPath").outputs["Glossy Depth"],
                                  0.5)
            dark = bc.math_node(nt, "MULTIPLY", bc.object_attribute(nt, "mr_remainder"),
                             bc.math_node(nt, "SUBTRACT", 1.0, reflected))
            tint = nt.nodes.new("ShaderNodeCombineXYZ")
            nt.links.new(bc.math_node(nt, "SUBTRACT", 1.0, dark), tint.inputs["X"])
            tint.inputs["Y"].default_value = tint.inputs["Z"].default_value = 1.0
            tinted = nt.nodes.new("ShaderNodeVectorMath")
            tinted.operation = "MULTIPLY"
            nt.links.new(add.outputs["Vector"], tinted.inputs[0])
            nt.links.new(tint.outputs["Vector"], tinted.inputs[1])
            nt.links.new(tinted.outputs["Vector"], em.inputs["Color"])
            self.mix_out = tinted.inputs[0]
            see_through = nt.nodes.new("ShaderNodeAddShader")
            nt.links.new(surface, see_through.inputs[0])
            nt.links.new(nt.nodes.new("ShaderNodeBsdfTransparent").outputs["BSDF"], see_through.inputs[1])
            opaque = nt.nodes.new("ShaderNodeMixShader")
            nt.links.new(bc.object_attribute(nt, "mr_opaque"), opaque.inputs["Fac"])
            nt.links.new(see_through.outputs["Shader"], opaque.inputs[1])
            nt.links.new(surface, opaque.inputs[2])
            surface = opaque.outputs["Shader"]
            scene.view_layers[0].lightgroups.add(name=name)
            self.obj.lightgroup = name
            bc.set_switch(self.obj, "mr_opaque", 0.0)
            bc.set_switch(self.obj, "mr_remainder", 0.0)
        nt.links.new(surface, out.inputs["Surface"])
        self.obj.data.materials.append(mat)
        self.images: dict = {}
        self._placed = None   # (K, code space, depth) of the last `place`

    def place(self, K, cs: CodeSpace, depth_mm: float):
        """Put the plane at camera depth `depth_mm`, spanning the code space's extent in image pixels."""
        key = (np.asarray(K, np.float64).tobytes(), cs, float(depth_mm))
        if self._placed == key:   # moving a mesh re-syncs it
            self.cs = cs
            return
        self._placed = key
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
            raise InputError(path, f"image is {rgb.shape[1]}x{rgb.shape[0]}, the view is {width}x{height}")
        self.photo.image = self._image(("photo", path), lambda: rgb.astype(np.float32))
        (u0, u1), (v0, v1) = self.cs.extent("x"), self.cs.extent("y")
        # UV (s, t) -> image uv: u = u0 + s (u1 - u0); img_s = (u + 0.5) / W; t runs bottom-up.
        m = self.mapping.inputs
        m["Scale"].default_value = ((u1 - u0) / width, (v1 - v0) / height, 1)
        m["Location"].default_value = ((u0 + 0.5) / width, 1 - (v1 + 0.5) / height, 0)
        self._link(self.photo.outputs["Color"])

    def _link(self, socket):
        if not any(link.from_socket == socket for link in self.mix_out.links):  # a relink recompiles the shader
            self.nt.links.new(socket, self.mix_out)


class ScreenStack:
    """Every frame of a view in one render: see-through screen layers, one per frame, each in its own light group
    (render pass `Combined_<layer name>`). Layer i sits i * STEP_MM behind the screen depth and spans the same
    frustum, so a ray from the camera centre reads the same texel on every layer; a ray bent by theta reads points
    i * STEP_MM * tan(theta) apart (under 0.03 mm for 16 layers): only a ray landing that close to a texel edge
    may read the neighbouring texel on some layers, and then decodes to either texel, equally far (half a texel)
    from where it landed. Layer 0, the white screen, sits at the screen depth itself; made opaque it is the
    screen of the rho frame."""

    STEP_MM = 0.001   # 16 float32 ulps at 1 m: the layers never merge in Cycles' intersection tests

    def __init__(self, scene):
        self.scene = scene
        self.layers: list[Screen] = []

    def names(self, n: int) -> list[str]:
        """Light-group names of the first n layers: white, black, then code frame 0, 1, ..."""
        return (["mr_white", "mr_black"] + [f"mr_code_{i:03d}" for i in range(max(0, n - 2))])[:n]

    def show(self, K, cs: CodeSpace, depth_mm: float, frames: list, packed: bool) -> list[str]:
        """White, black and `frames` on layers 0, 1, 2...; unused layers hidden. Returns the pass names."""
        names = self.names(len(frames) + 2)
        while len(self.layers) < len(names):
            self.layers.append(Screen(self.scene, self.names(len(self.layers) + 1)[-1], layer=True))
        for i, layer in enumerate(self.layers):
            bc.set_hidden(layer.obj, i >= len(names))
        for i in range(len(names)):
            layer = self.layers[i]
            layer.place(K, cs, depth_mm + i * self.STEP_MM)
            if i < 2:
                layer.show_level(1.0 - i)
            else:
                layer.show_frame(frames[i - 2], packed)
        return [f"Combined_{n}" for n in names]

    def hide(self) -> None:
        for layer in self.layers:
            bc.set_hidden(layer.obj, True)

    def front_opaque(self, opaque: bool, remainder: bool = False) -> None:
        """Layer 0 (white) stops every ray: the white screen of the rho frame, nothing behind it; remainder: it
        lights only paths with a reflection (see Screen)."""
        bc.set_switch(self.layers[0].obj, "mr_opaque", float(opaque))
        bc.set_switch(self.layers[0].obj, "mr_remainder", float(remainder))
