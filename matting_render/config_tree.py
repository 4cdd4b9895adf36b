"""The config tree both packages read their YAML configs with (matting_render.config: datasets; reflow6d.config:
training): a file may start from another with `base: FILE` (relative to the including file; mappings merge key by
key, the including file wins; cycles refused), and `--set SECTION.KEY=VALUE` (any depth: `splits.test.views=20`)
overrides a value after the file is read. Each package's typed parser validates the result; an override's bad
value is one InputError naming `--set KEY=VALUE`. No numpy, no torch, no click: the learner machine reads packed
configs with it (JSON values instead of YAML).
"""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from .errors import InputError
from .io import read_yaml

# the stock configs, by kind: `--config NAME` (or an old `configs/NAME.yaml`) finds them when no such file exists
# the checkout's configs/, else the copy an installed package carries (pyproject's package-dir)
_HERE = Path(__file__).resolve().parent
_CONFIGS = _HERE.parent / "configs" if (_HERE.parent / "configs" / "datasets").is_dir() else _HERE / "configs"
STOCK = {"dataset": _CONFIGS / "datasets", "train": _CONFIGS / "train"}


def resolve_config(value, kind: str) -> Path:
    """The config file `value` names: the file itself when it exists; else, for a bare name (`tod`, `demo.yaml`)
    or a path in a folder called `configs` (the layout before configs/ was split), the stock config of that name
    and `kind` (STOCK); else `value` as it is (reading it then says it is not found)."""
    p = Path(value)
    if p.is_file():
        return p
    name = p.name if p.suffix in (".yaml", ".yml") else f"{p.name}.yaml"
    # a bare name, an old configs/NAME.yaml, or a checkout path configs/datasets|train/NAME.yaml run elsewhere
    stock_path = p.parent.name == "configs" or (p.parent.parent.name == "configs" and p.parent.name == STOCK[kind].name)
    if (len(p.parts) == 1 or stock_path) and (STOCK[kind] / name).is_file():
        return STOCK[kind] / name
    return p


def stock_config_lines(kind: str) -> list[str]:
    """What `matting-render configs` / `reflow6d configs` print: one line per stock config, then where they are."""
    return [f"{name:24} {what}" for name, what in stock_configs(kind)] + [
        f"({STOCK[kind]}; `--config NAME` takes one of these names, or any file)"]


def stock_configs(kind: str) -> list[tuple[str, str]]:
    """(name, what its opening comment says) of every stock config of `kind`, sorted by name."""
    out = []
    for f in sorted(STOCK[kind].glob("*.yaml")):
        lines = []
        for line in f.read_text().splitlines():
            if not line.startswith("#"):
                break
            lines.append(line.lstrip("# ").strip())
        first = " ".join(lines).split(". ")[0].rstrip(".")
        out.append((f.stem, first if len(first) <= 90 else first[:first.rfind(" ", 0, 87)] + " ..."))
    return out


def read_config_file(path) -> dict:
    """The mapping of a YAML config with its `base: FILE` chain merged in."""
    return _read_chain(Path(path), ())


def _read_chain(path: Path, chain: tuple[Path, ...]) -> dict:
    path = path.resolve()
    if path in chain:
        loop = " -> ".join(p.name for p in (*chain, path))
        raise InputError(chain[-1], f"base: cycle ({loop})")
    d = read_yaml(path, "config file")
    d = {} if d is None else d
    if not isinstance(d, dict):
        raise InputError(path, "config must be a mapping of sections")
    if "base" not in d:
        return d
    d = dict(d)
    base = d.pop("base")
    if not isinstance(base, str) or not base:
        raise InputError(path, f"base: expected a file name, got {base!r}")
    base_path = path.parent / base
    if not base_path.is_file():
        raise InputError(path, f"base: {base_path} not found")
    return merge(_read_chain(base_path, (*chain, path)), d)


def merge(base: dict, over: dict) -> dict:
    """`over` on top of `base`, mappings key by key (an empty mapping in `over` keeps the base's)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(out.get(k), dict) and (isinstance(v, dict) or v is None):
            out[k] = merge(out[k], v or {})
        else:
            out[k] = v
    return out


def yaml_value(raw: str, source: str, key: str):
    import yaml

    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError:
        raise InputError(source, f"{key}: value {raw!r} is not valid YAML") from None


def json_value(raw: str, source: str, key: str):
    """An override's value as JSON (numbers, true / false, null, lists), else the text itself (names, paths)."""
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def parse_override(text: str, source: str, parse_value=yaml_value) -> tuple[str, object]:
    """'SECTION.KEY=VALUE' -> ('SECTION.KEY', value); InputError naming `source` when it is not of that form."""
    key, sep, raw = text.partition("=")
    if not sep or "." not in key or not all(key.split(".")):
        raise InputError(source, "expected SECTION.KEY=VALUE")
    return key, parse_value(raw, source, key)


def set_key(d: dict, key: str, value, source: str) -> dict:
    """A copy of `d` with the dotted `key` set to `value` (missing mappings on the way created); InputError when
    a part of the way is a value, not a mapping."""
    head, _, rest = key.partition(".")
    if not rest:
        return dict(d, **{head: value})
    sub = d.get(head)
    if sub is None:
        sub = {}
    if not isinstance(sub, dict):
        raise InputError(source, f"{head}: is {sub!r}, not a section: cannot set {key}")
    return dict(d, **{head: set_key(sub, rest, value, source)})


def with_overrides(d: dict, overrides, settings, validate: Callable[[dict, object], object], parse_value=None):
    """validate(d, source) of the file's mapping (errors name the file), then after each override (`--set` texts,
    then `settings`: (label, 'SECTION.KEY', value) of typed command-line options), errors naming it. Returns the
    last validated result."""
    result = validate(d, None)
    for text in overrides:
        label = f"--set {text}"
        key, value = parse_override(text, label, parse_value or yaml_value)
        d = set_key(d, key, value, label)
        result = validate(d, label)
    for label, key, value in settings:
        d = set_key(d, key, value, label)
        result = validate(d, label)
    return result
