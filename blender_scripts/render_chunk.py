"""A dataset chunk in one Blender process (run by matting_render.render.jobs.render_chunk): the scene images of
render_scene.py, then the calibration views of render_calibration.py.

Job: {"images": [SceneImage as dict, ...], "views": [MatteView as dict, ...], "threads": N, "device": D}. One
process instead of two saves a Blender start per chunk, and each mesh file's shading mesh is computed once (normals'
per-process cache).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bcommon as bc  # noqa: E402
import render_calibration  # noqa: E402
import render_scene  # noqa: E402


def main(job):
    hw = bc.job_hardware(job)
    scene_job = {"images": job["images"], **hw}
    matte_job = {"views": job["views"], **hw}
    return {**render_scene.main(scene_job), **render_calibration.main(matte_job)}


if __name__ == "__main__":
    bc.run_main(main)
