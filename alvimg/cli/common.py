"""Option helpers shared by the commands: one spelling per idea, old spellings deprecated.

Every command names an option after the settings field it fills, takes its default and choices
from the library, and keeps an old spelling for one release with one ``warning:`` line.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import click

from alvimg.errors import AlvimgError


def deprecated(old: str, new: str) -> None:
    """Say once on stderr that ``old`` still works but ``new`` is its name now."""
    click.echo(f"warning: {old} is deprecated; use {new}", err=True)


class DeprecatedChoice(click.Choice):
    """A choice among the library's names that also takes old names (with a deprecation line).

    Only the current names are listed in ``--help``.
    """

    def __init__(self, choices, old: Mapping[str, str], option: str):
        super().__init__(list(choices))
        self.old = dict(old)
        self.option = option

    def convert(self, value, param, ctx):
        if value in self.old:
            deprecated(f"{self.option} {value}", f"{self.option} {self.old[value]}")
            value = self.old[value]
        return super().convert(value, param, ctx)


def listed(kind: Callable = str, choices=None) -> Callable:
    """Callback of a ``multiple=True`` option: one value per use of the option.

    An old comma-separated list (``--worlds 1,3``) is still split, with a deprecation line;
    empty items are dropped (``--extra-fake ''`` gives no value).
    """

    def callback(ctx, param, values):
        out = []
        for text in values:
            if "," in text:
                flag = param.opts[0]
                deprecated(f"{flag} '{text}'", f"{flag} once per value")
            for item in text.split(","):
                item = item.strip()
                if not item:
                    continue
                try:
                    value = kind(item)
                except ValueError:
                    value = None
                if value is None or (choices is not None and value not in choices):
                    what = f"one of {', '.join(map(str, choices))}" if choices else kind.__name__
                    raise AlvimgError(f"{param.opts[0]} {item!r} must be {what}")
                out.append(value)
        return tuple(out)

    return callback


def given(ctx: click.Context, name: str) -> bool:
    """Whether the user set parameter ``name`` on the command line (not its default)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source != click.core.ParameterSource.DEFAULT
