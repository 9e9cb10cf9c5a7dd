"""The ``alvimg`` command: a thin click group, one module per command under ``alvimg.cli``.

Each command parses its options into a settings dataclass and calls the library; library errors
(:class:`alvimg.errors.AlvimgError`) become one line on stderr and exit status 2, and an
interrupt says how to resume.
"""

from __future__ import annotations

import importlib
import sys

import click

from alvimg import __version__
from alvimg.errors import AlvimgError
from alvimg.utils import set_progress, setup_logging

# (module under alvimg.cli, attribute): one line per command; modules are imported lazily so
# that `alvimg --help` stays fast and a command's heavy dependencies load only when it runs.
COMMANDS = {
    "simulate": ("simulate", "simulate"),
    "render": ("render", "render"),
    "evaluate": ("evaluate", "evaluate"),
    "poses": ("poses", "poses"),
    "import": ("logs", "import_cmd"),
    "export": ("export", "export_cmd"),
    "home": ("online", "home"),
    "replay": ("online", "replay"),
    "sweep": ("sweep", "sweep"),
}

# One line per command for `alvimg --help` (click would cut each docstring's first sentence).
SHORT_HELP = {
    "simulate": "Re-run the paper's simulation study (Table 2, worlds 1-4).",
    "render": "Render synthetic panoramas with exact truth into a dataset.",
    "evaluate": "Score homing over a dataset, photos or a robot log.",
    "poses": "Recover capture poses from the panoramas with COLMAP.",
    "import": "Import a ROS bag, bob_robotics database or TUM/EuRoC folder.",
    "export": "Write a dataset as a ROS bag (CompressedImage + Odometry).",
    "home": "Homing direction from one panorama towards a home snapshot.",
    "replay": "Run online homing along a whole log; CSV and plot.",
    "sweep": "Run a parameter study (TOML spec) serially or on a Dask cluster.",
}


class LazyGroup(click.Group):
    """A group that imports a command's module only when that command is used."""

    def list_commands(self, ctx):
        return [name for name in COMMANDS if self._load(name) is not None]

    def get_command(self, ctx, name):
        return self._load(name)

    @staticmethod
    def _load(name):
        if name not in COMMANDS:
            return None
        module, attr = COMMANDS[name]
        try:
            mod = importlib.import_module(f"alvimg.cli.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"alvimg.cli.{module}":  # command not built (yet) in this checkout
                return None
            raise
        command = getattr(mod, attr, None)
        if command is not None and name in SHORT_HELP:
            command.short_help = SHORT_HELP[name]
        if command is not None:
            _add_global_options(command)
        return command

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except AlvimgError as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(2)
        except OSError as exc:  # read-only folder, full disk, file size limit, a path in the way
            click.echo(f"error: {os_error_text(exc)}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt as exc:
            _STOP["said"] = True  # the SIGTERM watcher's own line would repeat this one
            click.echo(f"{_stopped(exc)}: {KEPT}", err=True)
            ctx.exit(143 if isinstance(exc, Terminated) else 130)

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        """click's main, with its usage errors as one ``error:`` line (exit 2), not three."""
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.UsageError as exc:
            if not standalone_mode:
                raise
            where = f"{exc.ctx.command_path}: " if exc.ctx is not None else ""
            hint = f" (see {exc.ctx.command_path} --help)" if exc.ctx is not None else ""
            message = " ".join(exc.format_message().split())
            click.echo(f"error: {where}{message}{hint}", err=True)
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            if not standalone_mode:
                raise
            click.echo(f"error: {' '.join(exc.format_message().split())}", err=True)
            sys.exit(exc.exit_code)
        except click.Abort:
            if not standalone_mode:
                raise
            click.echo("aborted", err=True)
            sys.exit(1)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


def _quiet(ctx, param, value) -> None:
    if value:
        setup_logging(-1)
        set_progress(False)


def _verbose(ctx, param, value) -> None:
    if value:
        setup_logging(value)


# The group's options, also accepted after the command (``alvimg evaluate DS -q``).
GLOBAL_OPTIONS = (
    ("-q", "--quiet", {"is_flag": True, "callback": _quiet}),
    ("-v", "--verbose", {"count": True, "callback": _verbose}),
)


def _add_global_options(command: click.Command) -> None:
    """Give ``command`` (every command of a group) the group's -q/-v, once."""
    for sub in command.commands.values() if isinstance(command, click.Group) else [command]:
        if any("--quiet" in p.opts for p in sub.params):
            continue
        for short, long, kw in GLOBAL_OPTIONS:
            sub.params.append(
                click.Option(
                    [short, long],
                    expose_value=False,
                    is_eager=True,
                    help="As before the command: "
                    + ("only warnings and errors." if long == "--quiet" else "more log output."),
                    **kw,
                )
            )


def os_error_text(exc: OSError) -> str:
    """One line for an operating-system error: the path(s), then the reason."""
    reason = exc.strerror or str(exc)
    paths = [p for p in (exc.filename, exc.filename2) if p is not None]
    if not paths:
        return reason
    return f"{' -> '.join(str(p) for p in paths)}: {reason}"


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="alvimg")
@click.option(
    "-v",
    "--verbose",
    count=True,
    help="More log output: -v progress notes (cache use, work folders), -vv debug.",
)
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors; no progress bars.")
def cli(verbose: int, quiet: bool) -> None:
    """Average Landmark Vector visual homing on panoramic images.

    \b
    Typical jobs:
      alvimg evaluate datasets/office_grid     score homing over a capture grid
      alvimg simulate --paper                  re-run the paper's simulation study
      alvimg render office -o OUT              render a synthetic dataset with truth

    Run `alvimg COMMAND --help` for each command's options.
    """
    setup_logging(-1 if quiet else max(0, verbose))
    set_progress(not quiet)


KEPT = "finished work is kept; rerun the command to resume"


class Terminated(KeyboardInterrupt):
    """SIGTERM (what ``timeout`` and job schedulers send), ended as Ctrl-C is."""


def _stopped(exc: KeyboardInterrupt) -> str:
    return "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"


# Seconds a SIGTERM waits for Python to get control back (the interpreter runs a signal
# handler only between bytecodes, so not during a long native call such as COLMAP's mapper);
# then the process ends at once with the same line. Finished outputs are complete either way
# (written atomically); a rerun cleans up the temporaries.
SIGTERM_GRACE_S = 5.0
_STOP = {"said": False}  # the interrupted line was printed


def _quiet_colmap() -> None:
    """No more COLMAP log lines: a stopped COLMAP call logs an error line per thread."""
    colmap = sys.modules.get("pycolmap")
    if colmap is not None:
        colmap.logging.minloglevel = 3


def _on_sigterm(signum, frame) -> None:
    _quiet_colmap()  # pycolmap runs this handler from inside its call, then stops the call
    raise Terminated


def handle_sigterm() -> None:
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt: one line, exit 143), and ends
    the process after :data:`SIGTERM_GRACE_S` if the interpreter is stuck in native code.

    The C-level handler writes each signal's number to a wake-up pipe at once, even while the
    main thread is in native code; a watcher thread reads it and starts the grace period.
    """
    import os
    import signal
    import threading

    signal.signal(signal.SIGTERM, _on_sigterm)
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    def in_child() -> None:
        # A forked worker ends on SIGTERM as by default, and never writes into this pipe
        # (the parent would take the worker's SIGTERM for its own).
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.close(read_fd)
        os.close(write_fd)

    os.register_at_fork(after_in_child=in_child)

    def watch() -> None:
        while True:
            got = os.read(read_fd, 64)
            if not got:
                return
            if signal.SIGTERM in got:
                threading.Event().wait(SIGTERM_GRACE_S)
                _quiet_colmap()
                if not _STOP["said"]:
                    os.write(2, f"{_stopped(Terminated())}: {KEPT}\n".encode())
                os._exit(143)

    threading.Thread(target=watch, daemon=True, name="alvimg-sigterm").start()


def main() -> None:
    handle_sigterm()
    cli(prog_name="alvimg")


if __name__ == "__main__":
    sys.exit(main())
