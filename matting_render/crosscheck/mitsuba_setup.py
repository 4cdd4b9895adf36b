"""Which Mitsuba 3 variant the cross-check runs: the libLLVM search and the variant choice.

`cuda_ad_rgb` (vectorised on an NVIDIA GPU) when CUDA is there; `llvm_ad_rgb` (vectorised on the CPU) needs a
libLLVM >= MIN_LLVM for drjit; without one, `scalar_rgb` runs the same kernels ray by ray. drjit reads
DRJIT_LIBLLVM_PATH when its LLVM backend starts, so the search sets it before the first `mi.set_variant`.
See docs/CROSSCHECK.md, "Mitsuba variant".
"""
from __future__ import annotations

import glob
import os
import re
import sys

from ..errors import InputError
from ..render.devices import nvidia_driver_present

CUDA_VARIANT = "cuda_ad_rgb"   # Mitsuba's CUDA variants trace with OptiX: --device cuda and optix both mean it
AUTO_VARIANTS = (CUDA_VARIANT, "llvm_ad_rgb", "scalar_rgb")    # what auto picks from, in this order
MIN_LLVM = 16             # Debian's libLLVM 15 aborts drjit ("Cannot select: fminimum"); 19 is known good
LLVM_GLOBS = (
    "/usr/lib/*-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
)


def _llvm_major(path: str) -> int | None:
    m = re.search(r"libLLVM(?:-|\.so\.|\.)(\d+)", os.path.basename(path)) or re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm(patterns=LLVM_GLOBS) -> str | None:
    """The newest libLLVM (major >= MIN_LLVM) matching `patterns`, or None."""
    best = None
    for pat in patterns:
        for p in glob.glob(pat):
            major = _llvm_major(p)
            if major is not None and major >= MIN_LLVM and os.path.isfile(p) and (best is None or major > best[0]):
                best = (major, p)
    return best[1] if best else None


def select_variant(variant: str = "auto", device: str = "auto") -> str:
    """Set and return the Mitsuba variant. auto: cuda_ad_rgb when an NVIDIA driver is found and the variant loads
    (unless `device` is cpu; `device` cuda or optix requires it), else llvm_ad_rgb when a usable libLLVM is
    found, else scalar_rgb. A variant or device that cannot run here is an InputError naming the flag.

    DRJIT_LIBLLVM_PATH, when already set to an existing file, is trusted as given.
    """
    import mitsuba as mi

    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    lib = env if env and os.path.isfile(env) else find_libllvm()
    if lib and mi.variant() is None:          # drjit reads it when its LLVM backend starts
        os.environ["DRJIT_LIBLLVM_PATH"] = lib
    if variant != "auto":
        return _set_named(mi, variant, device)
    current = mi.variant()
    if current in AUTO_VARIANTS and (device == "auto" or (current == CUDA_VARIANT) == (device != "cpu")):
        return current
    if device != "cpu" and nvidia_driver_present():
        why = _try_cuda(mi)
        if why is None:
            return CUDA_VARIANT
        print(f"crosscheck: {CUDA_VARIANT} unavailable ({why})", file=sys.stderr)
    if device not in ("auto", "cpu"):
        raise InputError("--device", f"{device}: Mitsuba's {CUDA_VARIANT} cannot run here (no NVIDIA GPU and "
                                     "driver, or the variant does not load); use --device cpu or auto")
    if lib:
        try:
            mi.set_variant("llvm_ad_rgb")
            return "llvm_ad_rgb"
        except Exception as e:  # noqa: BLE001 -- library present but not loadable by drjit (any error type)
            print(f"crosscheck: llvm_ad_rgb unavailable with {lib} ({e}); using scalar_rgb", file=sys.stderr)
    mi.set_variant("scalar_rgb")
    return "scalar_rgb"


def _set_named(mi, variant: str, device: str) -> str:
    """`--variant NAME`: set it, or one line on why it cannot run with `device` here."""
    on_gpu = variant.startswith("cuda")
    if device != "auto" and on_gpu != (device != "cpu"):
        raise InputError("--variant", f"{variant} runs on the {'GPU' if on_gpu else 'CPU'}, --device {device} "
                                      "asks otherwise")
    if mi.variant() == variant:
        return variant
    if on_gpu:
        why = _try_cuda(mi, variant) if nvidia_driver_present() else "no NVIDIA driver found (libcuda, /dev/nvidia*)"
        if why is not None:
            raise InputError("--variant", f"{variant} needs a CUDA GPU: {why}")
        return variant
    mi.set_variant(variant)
    return variant


def _try_cuda(mi, variant: str = CUDA_VARIANT) -> str | None:
    """Set a CUDA variant; None when it loads and drjit's CUDA backend is up, else why not (variant unchanged)."""
    import drjit as dr

    before = mi.variant()
    try:
        mi.set_variant(variant)
        if dr.has_backend(dr.JitBackend.CUDA):
            return None
        why = "drjit's CUDA backend did not start"
    except Exception as e:  # noqa: BLE001 -- a missing or mismatched driver raises anything
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
    if before is not None:
        mi.set_variant(before)
    return why


def libllvm_in_use(variant: str) -> str | None:
    """The libLLVM drjit was pointed at when `variant` is an LLVM one (for the report), else None."""
    return os.environ.get("DRJIT_LIBLLVM_PATH") if variant.startswith("llvm") else None
