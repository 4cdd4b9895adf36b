"""Which device Cycles renders on (`--device auto|cpu|cuda|optix`) and the Cycles settings of each device.

`auto` picks OptiX, else CUDA, else the CPU. Cycles finds GPUs only through the NVIDIA driver's libcuda, so a
machine without libcuda or without an NVIDIA device node is the CPU at once; elsewhere one short Blender process
(`blender_scripts/devices.py`) lists the devices Cycles sees, once per process. The jobs carry the resolved name
("cpu", "cuda" or "optix") into Blender, where `bcommon.apply_device` applies DEVICE_SETTINGS per scene.
docs/RENDERING.md, "Devices". Imports neither bpy nor torch: the Blender scripts import it.
"""
from __future__ import annotations

import ctypes.util
import functools
import glob
import os
import sys
from dataclasses import dataclass

from ..errors import InputError

DEVICE_CHOICES = ("auto", "cpu", "cuda", "optix")
GPU_DEVICES = ("optix", "cuda")            # auto's order: OptiX (RT cores) before plain CUDA
NAMES = {"cpu": "CPU", "cuda": "CUDA", "optix": "OptiX"}
DEVICE_HELP = "Cycles device: auto = OptiX, else CUDA, else the CPU (docs/RENDERING.md, Devices)."


@dataclass(frozen=True)
class DeviceSettings:
    """Cycles settings of one device. threads (the job's, `work.worker_threads`) are set on every device: on a
    GPU they build the BVH and sync the scene."""

    cycles_type: str          # the preferences' compute_device_type ("NONE": the CPU)
    tile_size: int            # px; 2048 holds a whole TOD image (1280x720) in one tile on either device
    persistent_data: bool     # keep the BVH and images between a process's renders (a chunk's views)
    denoise_on_gpu: bool      # OpenImageDenoise on the GPU for the RGB images (Cycles falls back to the CPU)


DEVICE_SETTINGS = {
    "cpu": DeviceSettings("NONE", 2048, True, False),
    "cuda": DeviceSettings("CUDA", 2048, True, True),
    "optix": DeviceSettings("OPTIX", 2048, True, True),
}


def resolve_device(requested: str, available: dict[str, list[str]], why_none: str = "") -> str:
    """The device to render on: `requested` (DEVICE_CHOICES) given the GPUs Cycles sees ({"cuda": [names],
    "optix": [names]}). A GPU asked for by name that is not there is an InputError naming --device (and
    `why_none`)."""
    if requested not in DEVICE_CHOICES:
        raise InputError("--device", f"unknown device {requested!r}; choose one of {', '.join(DEVICE_CHOICES)}")
    if requested == "auto":
        return next((d for d in GPU_DEVICES if available.get(d)), "cpu")
    if requested != "cpu" and not available.get(requested):
        why = f" ({why_none})" if why_none else ""
        raise InputError("--device", f"{requested}: no {NAMES[requested]} device on this machine{why}; use "
                                     "--device cpu or auto")
    return requested


@functools.lru_cache(maxsize=1)
def nvidia_driver_present() -> bool:
    """libcuda (what Cycles and drjit load for CUDA and OptiX) and an NVIDIA device node (/dev/dxg under WSL)."""
    nodes = glob.glob("/dev/nvidia[0-9]*") or os.path.exists("/dev/dxg")
    return bool(nodes) and ctypes.util.find_library("cuda") is not None


@functools.lru_cache(maxsize=1)
def available_devices() -> tuple[dict[str, list[str]], str]:
    """({"cuda": [names], "optix": [names]}, where that came from); one Blender probe per process at most."""
    if not nvidia_driver_present():
        return {}, "no NVIDIA driver found (libcuda, /dev/nvidia*)"
    from .jobs import run_blender_script

    try:
        found = run_blender_script("devices.py", {})
    except InputError as e:     # a driver that crashes Cycles' device query: render on the CPU
        return {}, f"the Cycles device probe failed: {e.problem}"
    listed = {d: list(found.get(d, [])) for d in GPU_DEVICES}
    return listed, "Cycles lists " + ("; ".join(f"{NAMES[d]}: {', '.join(v)}" for d, v in listed.items() if v)
                                      or "no CUDA or OptiX device")


def gpu_ids(device: str, available: dict[str, list[str]], env) -> list[str]:
    """The node's GPUs as CUDA_VISIBLE_DEVICES names them: the parent's own list where set (SLURM sets it per
    job), else 0 .. n-1 for the n GPUs Cycles lists. [] on the CPU."""
    if device == "cpu":
        return []
    visible = env.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return [v.strip() for v in visible.split(",") if v.strip()]
    return [str(i) for i in range(len(available.get(device, [])))]


def choose_device(requested: str = "auto") -> str:
    """Resolve `requested` and say the choice, one line on stdout (`device: cpu (auto: ...)`; stdout as the
    commands' other notes: a refusal stays the one line on stderr)."""
    from .jobs import share_gpus

    if requested == "cpu":
        print("device: cpu (--device cpu)", flush=True)
        share_gpus([])
        return "cpu"
    available, how = available_devices()
    device = resolve_device(requested, available, how)
    share_gpus(gpu_ids(device, available, os.environ))   # several GPUs: one per Blender worker
    if device == "cpu":
        why = f"auto: {how}"
    else:
        why = ("auto" if requested == "auto" else f"--device {requested}") + ": " + ", ".join(available[device])
    print(f"device: {device} ({why})", flush=True)
    return device


def choose_device_or_exit(requested: str) -> str:
    """choose_device for scripts without the CLI's error handling (the benches): a GPU that is not there is one
    line on stderr, exit 2."""
    try:
        return choose_device(requested)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
