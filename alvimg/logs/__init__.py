"""Robot logs to dataset folders: ROS bags, bob_robotics image databases, TUM and EuRoC sequences.

:func:`import_source` recognises the kind of a log, pairs its images with headings and
positions, subsamples, and writes a dataset folder per ``docs/CONVENTIONS.md``.
:func:`as_dataset` is the entry point for stages that accept "a dataset or a log": it returns a
dataset folder, importing into a cache once. :func:`list_topics` shows what a log holds.

Conversions (see :mod:`alvimg.logs.headings`): REP-103 / ENU orientations give
``heading = 90 deg - yaw``; positions keep ENU x (east), y (north), z (up).
"""

from __future__ import annotations

import re
from pathlib import Path

from alvimg import __version__
from alvimg.dataset import CAPTURES_CSV, DatasetMeta
from alvimg.errors import AlvimgError
from alvimg.logs import bob, sequences
from alvimg.logs.bags import TopicInfo, import_bag, is_bag, list_bag_topics
from alvimg.logs.common import ImportSettings, discard_empty_output, import_key, prepare_output
from alvimg.utils import logger, remove_stale_temporaries

__all__ = [
    "ImportSettings",
    "TopicInfo",
    "as_dataset",
    "detect_kind",
    "import_source",
    "is_log",
    "list_topics",
]

KINDS = ("dataset", "rosbag", "bob", "tum", "euroc")


def detect_kind(source: str | Path) -> str:
    """What ``source`` is: one of :data:`KINDS`; raises naming what was looked for."""
    path = Path(source)
    if not path.exists():
        raise AlvimgError(f"{path}: no such file or folder")
    if path.is_dir() and (path / CAPTURES_CSV).is_file():
        return "dataset"
    if is_bag(path):
        return "rosbag"
    if bob.is_bob_database(path):
        return "bob"
    if sequences.is_euroc(path):
        return "euroc"
    if sequences.is_tum(path):
        return "tum"
    raise AlvimgError(
        f"{path}: not a recognised log: expected a dataset folder (captures.csv), a ROS bag "
        f"(.bag, .db3, .mcap, or a folder with metadata.yaml), a bob_robotics database "
        f"(database_entries.csv), a TUM folder (rgb.txt) or a EuRoC folder (mav0/cam0/data.csv)"
    )


def is_log(source: str | Path) -> bool:
    """True for a robot log :func:`import_source` reads; False for a dataset folder or other."""
    try:
        return detect_kind(source) != "dataset"
    except AlvimgError:
        return False


def list_topics(source: str | Path) -> list[TopicInfo]:
    """The streams of a log: topics of a bag; the files read for the other kinds."""
    path = Path(source)
    kind = detect_kind(path)
    if kind == "rosbag":
        return list_bag_topics(path)
    if kind == "bob":
        return bob.list_bob(path)
    if kind in ("tum", "euroc"):
        return sequences.list_sequence(path, kind)
    raise AlvimgError(f"{path}: is already a dataset folder; there is nothing to list")


def import_source(
    source: str | Path, out: str | Path, settings: ImportSettings | None = None
) -> Path:
    """Import a robot log into the dataset folder ``out`` and return ``out``.

    Parameters
    ----------
    source : path
        A ROS 1 ``.bag``, a ROS 2 bag (folder, ``.db3`` or ``.mcap``), a bob_robotics
        ImageDatabase folder, or a TUM or EuRoC sequence folder.
    out : path
        A new (or empty) folder. Rerunning the same import into it resumes or, when finished,
        returns at once; a folder holding anything else is refused.
    settings : ImportSettings, optional

    Returns
    -------
    Path of the dataset folder (``captures.csv``, ``dataset.json``, ``images/``).
    """
    settings = settings or ImportSettings()
    source, out = Path(source), Path(out)
    kind = detect_kind(source)
    if kind == "dataset":
        raise AlvimgError(f"{source}: is already a dataset folder; use it directly")
    if out.resolve() == source.resolve() or out.resolve().is_relative_to(source.resolve()):
        raise AlvimgError(f"{out}: the output must not lie inside the source {source}")
    key = import_key(source, kind, settings)
    finished = prepare_output(out, key)  # refuses a folder that is not this import's
    remove_stale_temporaries(out)  # a killed run's half-written images
    if finished:
        logger.info("%s: already imported into %s", source, out)
        return out
    meta = DatasetMeta(
        name=source.stem if source.is_file() else source.name,
        provenance={
            "source": str(source.resolve()),
            "kind": kind,
            "import_key": key,
            "alvimg": __version__,
        },
    )
    importer = {
        "rosbag": import_bag,
        "bob": bob.import_bob,
        "tum": sequences.import_tum,
        "euroc": sequences.import_euroc,
    }[kind]
    try:
        return importer(source, out, settings, meta)
    except AlvimgError:
        discard_empty_output(out)  # a refused log leaves no half-made folder behind
        raise


def as_dataset(
    source: str | Path, cache_dir: str | Path, settings: ImportSettings | None = None
) -> Path:
    """A dataset folder for ``source``: itself if it is one, else its import under ``cache_dir``.

    The import goes to ``cache_dir/<name>-<key>``, keyed by the source's path, size, time and
    the settings, so a second call returns at once and a changed log is imported afresh.
    """
    source = Path(source)
    settings = settings or ImportSettings()
    kind = detect_kind(source)
    if kind == "dataset":
        return source
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", source.stem if source.is_file() else source.name)
    out = Path(cache_dir) / f"{name}-{import_key(source, kind, settings)}"
    return import_source(source, out, settings)
