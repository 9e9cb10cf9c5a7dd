"""Option helpers shared by the commands: one spelling per idea, old spellings deprecated.

Every command names an option after the settings field it fills, takes its default and choices
from the library, and keeps an old spelling for one release with one ``warning:`` line.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import click

from alvimg.errors import AlvimgError
from alvimg.validate import LATITUDE, WORKERS, Number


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


def field_default(cls, name: str):
    """The settings dataclass ``cls``'s own default of field ``name`` (the CLI never restates it)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


class NumberType(click.ParamType):
    """A click type checked by an :class:`alvimg.validate.Number` rule (finite, in range).

    ``nan``, ``inf``, a fraction where a whole number is needed and values out of range are
    refused while the command line is parsed, in one line naming the option.
    """

    def __init__(self, rule: Number):
        self.rule = rule
        self.name = "integer" if rule.whole else "float"

    def convert(self, value, param, ctx):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            number = value
        else:
            try:
                number = float(str(value).strip())
            except ValueError:
                self.fail(f"{value!r} is not a number: must be {self.rule.describe()}", param, ctx)
        why = self.rule.problem(number)
        if why is not None:
            self.fail(f"{value!r} {why}", param, ctx)
        return int(number) if self.rule.whole else float(number)


def number(cls, field: str) -> NumberType:
    """The click type of the option that fills ``cls.field``: the settings' own rule."""
    return NumberType(cls.number_rules[field])


def setting(cls, field: str, *flags: str, **kw):
    """A click option that fills field ``field`` of settings dataclass ``cls``.

    The parameter is named after the field, its default is the dataclass's (shown in
    ``--help``), and a boolean field becomes a flag; ``kw`` are click's (type, help, ...).
    A numeric field is typed by the settings' rule (:func:`number`), so the option refuses
    what the settings would.
    """
    default = field_default(cls, field)
    if isinstance(default, bool):
        kw.setdefault("is_flag", True)
    rule = getattr(cls, "number_rules", {}).get(field)
    if rule is not None:
        given_type = kw.get("type")
        if isinstance(given_type, tuple):
            kw["nargs"] = len(given_type)
        kw["type"] = NumberType(rule)
    return click.option(*flags, field, default=default, show_default=True, **kw)


WORKERS_HELP = "Worker processes: N, or 0 or -1 for every core"


def workers_option(help_text: str = WORKERS_HELP, dest: str = "workers", default=None):
    """``-j/--workers N``: one meaning in every command (0 or -1 = every core)."""
    suffix = "" if default is not None else " [default: every core]"
    return click.option(
        "-j",
        "--workers",
        dest,
        type=NumberType(WORKERS),
        default=default,
        show_default=default is not None,
        help=f"{help_text}{suffix}.",
    )


def resolve_workers(workers: int | None, every_core: int | None = None) -> int:
    """The workers that ``-j/--workers`` asks for; the one place where the CLI reads it.

    None (not given), 0 and -1 mean every core: ``every_core`` where the library has its own
    spelling for that (COLMAP's -1), else :func:`alvimg.parallel.resolve_workers`'s count.
    """
    if every_core is not None and (workers is None or workers in (0, -1)):
        return every_core
    from alvimg.parallel import resolve_workers as workers_of

    return workers_of(workers)


def take(options: dict, cls, exclude=()) -> dict:
    """Remove and return the entries of ``options`` that fill fields of ``cls``.

    Names in ``exclude`` stay (an option of the same name that belongs to other settings).
    """
    names = {f.name for f in dataclasses.fields(cls)} - set(exclude)
    return {name: options.pop(name) for name in list(options) if name in names}


def output_path(
    out: Path | None, old_out: Path | None, command: str, old: str = "a positional OUT"
) -> Path:
    """The output of ``command`` from ``-o/--out``, or from the deprecated positional OUT.

    ``old`` names the old spelling in the deprecation line.
    """
    if old_out is not None:
        if out is not None:
            raise AlvimgError(f"give the output once: -o {out} or OUT {old_out}, not both")
        deprecated(old, "-o/--out OUT")
        out = old_out
    if out is None:
        raise AlvimgError(f"{command} needs an output: -o/--out OUT")
    return Path(out)


def vertical_fov(new, old, old_flag: str = "--vfov"):
    """``--vertical-fov LO HI``, or its deprecated spelling ``old_flag`` (one, not both)."""
    if old is not None:
        if new is not None:
            raise AlvimgError(
                f"give the vertical field of view once: --vertical-fov, not {old_flag}"
            )
        deprecated(f"{old_flag} LO HI", "--vertical-fov LO HI")
        new = old
    return None if new is None else tuple(float(a) for a in new)


def vertical_fov_option(help_text: str):
    """``--vertical-fov LO HI`` (degrees, each a latitude; default None: the projection's own),
    spelled and checked alike in every command that reads or writes panoramas."""
    return click.option(
        "--vertical-fov",
        "vertical_fov_deg",
        type=NumberType(LATITUDE),
        nargs=2,
        default=None,
        metavar="LO HI",
        help=help_text,
    )


def mask_option(help_text: str):
    """``--mask IMAGE`` (white = use): read as an absolute path string ("" for none), as the
    feature settings keep it, in evaluate and poses alike."""
    return click.option(
        "--mask",
        type=click.Path(path_type=Path, dir_okay=False),
        default=None,
        callback=lambda ctx, param, value: os.path.abspath(value) if value else "",
        help=help_text,
    )


def projection_options(f):
    """``--projection`` and ``--vertical-fov LO HI`` of a command whose SOURCE can be a robot
    log: how the log's panoramas are imported (a dataset folder's dataset.json says it)."""
    from alvimg.conventions import PROJECTIONS

    f = vertical_fov_option(
        "A log's panoramas: latitude of the bottom and top image edges, degrees "
        "(needed for cylindrical)."
    )(f)
    return click.option(
        "--projection",
        type=click.Choice(PROJECTIONS),
        default=None,
        help="A log's panoramas: their projection [default: equirectangular, full sphere].",
    )(f)


def is_log_source(source) -> bool:
    """:func:`alvimg.logs.is_log`, without importing the log readers (a fifth of a command's
    start-up) for a dataset folder."""
    from alvimg.dataset import CAPTURES_CSV

    if (Path(source) / CAPTURES_CSV).is_file():
        return False
    from alvimg.logs import is_log

    return is_log(source)


def log_import_settings(source, projection: str | None, vertical_fov_deg):
    """The :class:`~alvimg.logs.ImportSettings` of ``--projection``/``--vertical-fov`` for a
    log SOURCE (None when neither is given); an error for a source that is not a log."""
    if projection is None and not vertical_fov_deg:
        return None
    if not is_log_source(source):
        raise AlvimgError(
            f"{source}: --projection/--vertical-fov describe a robot log's panoramas; a "
            "dataset folder's projection is in its dataset.json"
        )
    from alvimg.logs import ImportSettings

    return ImportSettings(
        projection=projection or "equirectangular",
        vertical_fov_deg=tuple(vertical_fov_deg) if vertical_fov_deg else None,
    )
