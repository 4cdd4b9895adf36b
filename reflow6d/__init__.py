"""A slim PyTorch ReFlow6D: 6D pose of transparent objects from refractive flow, attenuation and mask."""
import os as _os

from matting_render import __version__  # noqa: F401 -- one version string for both packages (pyproject's)

# torch._dynamo, imported by the optimizers and the ONNX exporter, makes its cache folder on import: in the user's
# cache rather than an empty $TMPDIR/torchinductor_USER left by every run (reflow6d compiles nothing by default)
_os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", _os.path.join(
    _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache"), "torchinductor"))
