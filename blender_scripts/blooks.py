"""A tabletop's surroundings inside Blender: the materials of scenes/textures.py looks (a tinted photo or one of
Blender's procedural textures between two colours, tiled every scale_mm, turned about the surface's normal) and
the floor under the table, so that no view ends in the sky's black lower half.
"""
from __future__ import annotations

import bcommon as bc
import bpy
import numpy as np

FLOOR_BELOW_MM = 750.0       # a table's height: the floor plane under its top
PHOTO_FLOOR = 0.2            # a photo's albedo is lifted into [0.2, 1] (its black is a dark grey, not a hole)
FLOOR_HALF_MM = 500000.0     # to within 0.1 deg of the horizon (a ray that misses it sees the black lower sky)

PROCEDURAL_NODES = {"noise": "ShaderNodeTexNoise", "voronoi": "ShaderNodeTexVoronoi", "wave": "ShaderNodeTexWave",
                    "checker": "ShaderNodeTexChecker", "brick": "ShaderNodeTexBrick",
                    "magic": "ShaderNodeTexMagic"}


def look_material(name: str, look: dict):
    """Principled BSDF with the look's texture on the surface's object coordinates (x, y in its plane)."""
    mat = bpy.data.materials.new(name)
    bc.enable_nodes(mat)
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = float(look["roughness"])
    coord, mapping = nt.nodes.new("ShaderNodeTexCoord"), nt.nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (1.0 / (float(look["scale_mm"]) * bc.MM),) * 3
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, np.radians(float(look["rotation_deg"])))
    nt.links.new(coord.outputs["Object"], mapping.inputs["Vector"])
    if look["kind"] == "photo":
        image = nt.nodes.new("ShaderNodeTexImage")
        image.image = bpy.data.images.load(look["path"], check_existing=True)
        image.extension = "MIRROR"                    # repeated by mirroring: no seams
        lift = nt.nodes.new("ShaderNodeMix")          # albedo PHOTO_FLOOR..1: a photo's black is a dark surface
        lift.data_type, lift.blend_type = "RGBA", "MIX"
        lift.inputs["Factor"].default_value = PHOTO_FLOOR
        lift.inputs["B"].default_value = (1.0, 1.0, 1.0, 1.0)
        tint = nt.nodes.new("ShaderNodeMix")
        tint.data_type, tint.blend_type = "RGBA", "MULTIPLY"
        tint.inputs["Factor"].default_value = 1.0
        tint.inputs["B"].default_value = (*look["tint"], 1.0)
        nt.links.new(mapping.outputs["Vector"], image.inputs["Vector"])
        nt.links.new(image.outputs["Color"], lift.inputs["A"])
        nt.links.new(lift.outputs["Result"], tint.inputs["A"])
        nt.links.new(tint.outputs["Result"], bsdf.inputs["Base Color"])
        return mat
    tex = nt.nodes.new(PROCEDURAL_NODES[look["kind"]])
    if "Detail" in tex.inputs:
        tex.inputs["Detail"].default_value = float(look["detail"])
    nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    for el, c in zip(ramp.color_ramp.elements, look["colors"], strict=True):
        el.color = (*c, 1.0)
    value = tex.outputs["Fac"] if "Fac" in tex.outputs else tex.outputs["Distance"]   # Voronoi has no Fac
    nt.links.new(value, ramp.inputs["Fac"])
    nt.links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def add_floor(scene, tab, index: int):
    """A square floor FLOOR_BELOW_MM under the table top (its look, else mid grey), pass index `index`."""
    h, z = FLOOR_HALF_MM, -FLOOR_BELOW_MM
    V = np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], np.float64)
    floor = bc.mesh_object(scene, "floor", V, np.array([[0, 1, 2], [0, 2, 3]]))
    floor.matrix_world = bc.pose_matrix(tab.R, tab.t)
    floor.pass_index = index
    if tab.floor_look:
        bc.set_material(floor, look_material("floor", tab.floor_look))
    else:
        mat = bpy.data.materials.new("floor")
        bc.enable_nodes(mat)
        mat.node_tree.nodes.get("Principled BSDF").inputs["Base Color"].default_value = (0.3, 0.3, 0.3, 1.0)
        bc.set_material(floor, mat)
    return floor
