"""`matting-render` command line: the group; the subcommands live in commands.py, imported when one is run or
listed. Heavy imports (bpy, mitsuba) stay inside the stage functions, so `--help` is quick."""
from __future__ import annotations

import importlib
import math
import sys

import click

from .errors import InputError

# name -> "module:click_command" ; order is the data flow.
COMMANDS = {
    "patterns": "matting_render.commands:patterns_cmd",
    "render": "matting_render.commands:render_cmd",
    "annotate": "matting_render.commands:annotate_cmd",
    "decode-graycode": "matting_render.commands:decode_cmd",
    "crosscheck": "matting_render.commands:crosscheck_cmd",
    "composite": "matting_render.commands:composite_cmd",
    "validate": "matting_render.commands:validate_cmd",
    "viz": "matting_render.commands:viz_cmd",
    "configs": "matting_render.commands:configs_cmd",
}


class Finite(click.FloatRange):
    """A float option that refuses nan and inf, which pass every range check (NaN compares false). Every float
    option of both packages uses it (tests/test_reliability.py checks)."""

    name = "float"

    def convert(self, value, param, ctx):
        v = super().convert(value, param, ctx)
        if not math.isfinite(v):
            self.fail(f"expected a finite number, got {value!r}", param, ctx)
        return v


class LazyGroup(click.Group):
    def __init__(self, *args, lazy: dict[str, str], **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy = lazy

    def list_commands(self, ctx):
        return list(self.lazy)

    def get_command(self, ctx, name):
        if name not in self.lazy:
            return None
        module, attr = self.lazy[name].split(":")
        return getattr(importlib.import_module(module), attr)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except InputError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)
        except click.UsageError as e:   # a bad option value is one line too, naming the option
            param = getattr(e, "param", None)
            where = (param.opts[0] if getattr(param, "opts", None) else getattr(param, "name", None)) or "usage"
            text = e.message if param and not isinstance(e, click.MissingParameter) else e.format_message()
            click.echo(f"error: {where}: {text}", err=True)
            sys.exit(2)
        except OSError as e:   # read-only folder, full disk, ...: the file and the system's reason, one line
            where = e.filename or "?"
            click.echo(f"error: {where}: {e.strerror or e}", err=True)
            sys.exit(2)


def make_group(lazy: dict[str, str], help: str) -> click.Group:
    from . import __version__

    group = LazyGroup(lazy=lazy, help=help, context_settings={"help_option_names": ["-h", "--help"]})
    return click.version_option(__version__, "--version", message="%(prog)s %(version)s")(group)


main = make_group(
    COMMANDS,
    "Render, decode and check ground-truth refractive mattes (flow, attenuation, mask) of glass objects.",
)

if __name__ == "__main__":
    main()
