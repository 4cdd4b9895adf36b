"""The matte recipe: how a Gray-code matte is rendered, one frozen type for every caller.

The dataset config holds it (`render:` keys of configs/*.yaml, `config.RenderConfig.matte`), annotate's options
hold it (its command-line options), and each Blender job carries it whole (`render.MatteView.recipe`), so a
default set here is the default everywhere. numpy-free: the Blender scripts import it.
"""
from __future__ import annotations

from dataclasses import dataclass

# rho: Cycles' adaptive sampling stops a pixel once its noise estimate is below this (after RHO_MIN_SAMPLES);
# measured on the analytic sphere at 64 samples: the same error against the exact rho, 20 % less time (pixels
# that see the screen directly stop at once). docs/RENDERING.md.
RHO_NOISE_THRESHOLD = 0.003
RHO_MIN_SAMPLES = 16
RHO_ESTIMATORS = ("split", "glass")


@dataclass(frozen=True)
class MatteRecipe:
    """The matte settings a dataset or an annotation chooses (docs/CONFIG.md, `render:`). Field order is the
    order of the `render:` keys in render_config.json."""

    rho_samples: int = 16                     # with the split estimator: the sampled reflections only
    rho_noise_threshold: float = RHO_NOISE_THRESHOLD  # Cycles adaptive sampling of rho (0: rho_samples everywhere)
    stack_frames: bool = True                 # code/white/black frames in one render (False: one render each)
    rho_estimator: str = "split"              # split: exact principal path + sampled reflections; glass: sampled
    code_subpixel: int = 4                    # code-space texels per pixel
    code_margin: int = 64                     # pixels the code screen reaches beyond each image border
