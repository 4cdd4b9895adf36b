"""Rigid-body drops inside Blender (run by matting_render.scenes.tabletop.settle_many): bodies fall onto a table and
settle, one independent world after another in one process (a Blender start per chunk of images, not per image).

Job: {"worlds": [{"bodies": [{"mesh_path", "R", "t"}, ...]}, ...], "table_half_mm": S, "frames": N, "threads": T}:
R, t place each model in the table frame (mm; z up, the table top is the plane z = 0, centred at the origin, 2S
wide). Bullet (Blender's rigid-body world): the table a passive box, each body an active convex hull (so the hulls,
which contain the meshes, never interpenetrate), friction 0.8, no bounce. Frames are stepped in order until every
body has moved under STILL_MM and STILL_DEG over STILL_FRAMES frames, or N frames have passed.
Result: {"worlds": [{"bodies": [{"R", "t"}], "frames": frames run, "settled": bool, "moved_mm": last frames'
largest translation}, ...]}.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bcommon as bc  # noqa: E402
import bpy  # noqa: E402
import numpy as np  # noqa: E402

from matting_render.geometry import rotation_angle_deg  # noqa: E402
from matting_render.io import read_mesh  # noqa: E402

FPS = 60
TABLE_DEPTH_MM = 50.0
STILL_MM, STILL_DEG, STILL_FRAMES = 0.1, 0.1, 20


def add_rigid(scene, obj, kind: str):
    bpy.context.view_layer.objects.active = obj
    for o in scene.objects:
        o.select_set(o is obj)
    bpy.ops.rigidbody.object_add(type=kind)
    rb = obj.rigid_body
    rb.friction = 0.8
    rb.restitution = 0.0
    rb.use_margin = True
    rb.collision_margin = 0.0002     # 0.2 mm: Bullet's default 40 mm would hold small objects in the air
    return rb


def pose_of(obj):
    M = np.array(obj.matrix_world)
    return M[:3, :3], M[:3, 3] / bc.MM


def main(job):
    worlds = job["worlds"]
    return {"worlds": [settle_world(w["bodies"], float(job["table_half_mm"]), int(job["frames"])) for w in worlds]}


def settle_world(bodies_job: list, s: float, frames: int) -> dict:
    scene = bc.reset_scene()
    scene.render.fps = FPS
    bpy.ops.rigidbody.world_add()
    world = scene.rigidbody_world
    world.substeps_per_frame = 10
    world.solver_iterations = 15
    world.point_cache.frame_start, world.point_cache.frame_end = 1, frames
    table = bc.link_object(scene, "table", bc.mesh_data("table", *box_arrays(s, s, TABLE_DEPTH_MM)))
    # Bullet's box is centred on the object's origin: the mesh is centred, the object lowered by half its depth
    table.matrix_world = bc.world_matrix(np.eye(3), [0.0, 0.0, -TABLE_DEPTH_MM / 2])
    rb = add_rigid(scene, table, "PASSIVE")
    rb.collision_shape = "BOX"
    bodies = []
    for i, b in enumerate(bodies_job):
        tm = read_mesh(b["mesh_path"])
        obj = bc.link_object(scene, f"body_{i}", bc.mesh_data(f"body_{i}", tm.vertices, tm.faces))
        obj.matrix_world = bc.world_matrix(b["R"], b["t"])
        rb = add_rigid(scene, obj, "ACTIVE")
        rb.collision_shape = "CONVEX_HULL"
        rb.mass = max(1e-3, float(abs(tm.volume)) * 2.5e-6)    # glass, 2.5 g/cm^3 (kg)
        rb.linear_damping, rb.angular_damping = 0.2, 0.8   # no rolling friction in Blender: a bottle would roll on
        # Bullet puts a body to sleep once slower than these for a while: resting poses, exactly still
        rb.use_deactivation = True
        rb.deactivate_linear_velocity, rb.deactivate_angular_velocity = 0.01, 0.1
        bodies.append(obj)
    history = []
    frame = 1
    for frame in range(1, frames + 1):
        scene.frame_set(frame)
        history.append([pose_of(o) for o in bodies])
        if len(history) > STILL_FRAMES and still(history[-STILL_FRAMES - 1], history[-1]):
            break
    moved = max_motion(history[max(0, len(history) - STILL_FRAMES - 1)], history[-1])
    return {"bodies": [{"R": R.tolist(), "t": t.tolist()} for R, t in history[-1]], "frames": frame,
            "settled": bool(moved[0] < STILL_MM and moved[1] < STILL_DEG), "moved_mm": moved[0]}


def box_arrays(hx, hy, depth):
    """A box centred at the origin (mm)."""
    import trimesh
    m = trimesh.creation.box(extents=[2 * hx, 2 * hy, depth])
    return np.asarray(m.vertices), np.asarray(m.faces)


def max_motion(a, b):
    """Largest translation (mm) and rotation (deg) of any body between two pose lists."""
    dt = max(float(np.linalg.norm(tb - ta)) for (_, ta), (_, tb) in zip(a, b, strict=True))
    dr = max(float(rotation_angle_deg(Ra, Rb)) for (Ra, _), (Rb, _) in zip(a, b, strict=True))
    return dt, dr


def still(a, b) -> bool:
    dt, dr = max_motion(a, b)
    return dt < STILL_MM and dr < STILL_DEG


if __name__ == "__main__":
    bc.run_main(main)
