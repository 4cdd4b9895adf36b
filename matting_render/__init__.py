"""Ground-truth refractive mattes for transparent objects: scene -> render -> decode -> BOP -> crosscheck."""


def _version() -> str:
    """The one version string (pyproject.toml's), for both packages' --version: the installed distribution's,
    else (a source checkout that was never installed) read from pyproject.toml beside the package."""
    from importlib import metadata
    try:
        return metadata.version("reflow6d-toolkit")
    except metadata.PackageNotFoundError:
        import tomllib
        from pathlib import Path
        try:
            with open(Path(__file__).resolve().parent.parent / "pyproject.toml", "rb") as f:
                return tomllib.load(f)["project"]["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "unknown"


__version__ = _version()
