"""Every leaf command of the ``alvimg`` CLI, for tests that check all of them alike."""

from __future__ import annotations

import click

from alvimg.cli import cli


def leaf_commands(cmd: click.Command = cli, path: tuple[str, ...] = ()):
    """``(path, command)`` for each command under ``cmd`` that is not a group, in order."""
    if isinstance(cmd, click.Group):
        for name in cmd.list_commands(None):
            yield from leaf_commands(cmd.get_command(None, name), (*path, name))
    else:
        yield path, cmd
