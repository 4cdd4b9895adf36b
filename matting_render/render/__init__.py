"""Rendering in headless Blender: the typed jobs (`jobs.MatteView` for a matte's frames, `jobs.SceneImage` for a
dataset image's RGB and data passes) and the subprocess that runs `blender_scripts/` on them, the Cycles device
(`devices`), the shading normals every renderer shares (`normals`). Hands frame folders (to `matte.decode`) and
raw.npz passes (to `dataset`) on disk. numpy-only: the Blender scripts import it.
"""
