"""Which Mitsuba 3 variant the cross-check runs: the libLLVM search and the variant choice.

`llvm_ad_rgb` (vectorised) needs a libLLVM >= MIN_LLVM for drjit; without one, `scalar_rgb` runs the same kernels
ray by ray. drjit reads DRJIT_LIBLLVM_PATH when its LLVM backend starts, so the search sets it before the first
`mi.set_variant`. See docs/CROSSCHECK.md, "Mitsuba variant".
"""
from __future__ import annotations

import glob
import os
import re

import click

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


def select_variant(variant: str = "auto") -> str:
    """Set and return the Mitsuba variant: llvm_ad_rgb when a usable libLLVM is found (auto), else scalar_rgb.

    DRJIT_LIBLLVM_PATH, when already set to an existing file, is trusted as given.
    """
    import mitsuba as mi

    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    lib = env if env and os.path.isfile(env) else find_libllvm()
    if lib and mi.variant() is None:          # drjit reads it when its LLVM backend starts
        os.environ["DRJIT_LIBLLVM_PATH"] = lib
    if variant != "auto":
        if mi.variant() != variant:
            mi.set_variant(variant)
        return variant
    current = mi.variant()
    if current in ("llvm_ad_rgb", "scalar_rgb"):
        return current
    if lib:
        try:
            mi.set_variant("llvm_ad_rgb")
            return "llvm_ad_rgb"
        except Exception as e:  # noqa: BLE001 -- library present but not loadable by drjit (any error type)
            click.echo(f"crosscheck: llvm_ad_rgb unavailable with {lib} ({e}); using scalar_rgb", err=True)
    mi.set_variant("scalar_rgb")
    return "scalar_rgb"


def libllvm_in_use(variant: str) -> str | None:
    """The libLLVM drjit was pointed at when `variant` is an LLVM one (for the report), else None."""
    return os.environ.get("DRJIT_LIBLLVM_PATH") if variant.startswith("llvm") else None
