"""The GPUs Cycles sees, per back end (run by matting_render.render.devices.available_devices as a subprocess).

Job: {} (threads, device and result_path as every job). Result: {"cuda": [names], "optix": [names], "compiled":
[back ends built into this bpy], "blender": version}. Only the device query: no scene, no render.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bcommon as bc  # noqa: E402
import bpy  # noqa: E402

# the order of _cycles.get_device_types() in Blender 5.0 (cycles/properties.py, CyclesPreferences)
BACK_ENDS = ("CUDA", "OPTIX", "HIP", "METAL", "ONEAPI", "HIPRT")


def main(job):
    import _cycles  # Cycles' C module: importable once bpy has registered the add-on

    compiled = [name for name, has in zip(BACK_ENDS, _cycles.get_device_types()) if has]
    found = {kind.lower(): [d[0] for d in _cycles.available_devices(kind) if d[1] == kind]
             if kind in compiled else [] for kind in ("CUDA", "OPTIX")}
    return {**found, "compiled": compiled, "blender": bpy.app.version_string}


if __name__ == "__main__":
    bc.run_main(main)
