"""The one exception type that the CLI turns into a one-line error and a non-zero exit."""

from __future__ import annotations


class AlvimgError(ValueError):
    """Bad input or an unrecoverable condition, with a message that names the file and value.

    Library code raises this (or a subclass) at public boundaries; ``alvimg.cli`` prints
    ``error: <message>`` and exits with status 2, never a traceback.
    """


class DatasetError(AlvimgError):
    """A dataset folder, its ``captures.csv``/``dataset.json`` or one of its images is invalid."""
