"""``alvimg export DATASET -o OUT``: a dataset folder written as a ROS bag (the inverse of import)."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import click

from alvimg.cli.common import output_path, setting
from alvimg.logs.bags import STORAGES, ExportSettings

# The bag format a suffix asks for; a name without one of these needs --storage.
STORAGE_OF_SUFFIX = {".bag": "ros1", ".mcap": "mcap", ".db3": "sqlite3"}


@click.command("export")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("old_out", metavar="[OUT]", type=click.Path(path_type=Path), required=False)
@click.option(
    "-o",
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="The bag to write: .bag (ROS 1), .mcap or .db3 (ROS 2; that one file); another "
    "name with --storage: a ROS 2 bag folder. A second argument OUT still works, deprecated.",
)
@click.option(
    "--storage",
    type=click.Choice(STORAGES),
    default=None,
    help="Bag format [default: from OUT's suffix: "
    + ", ".join(f"{suffix} {name}" for suffix, name in STORAGE_OF_SUFFIX.items())
    + "].",
)
@setting(ExportSettings, "image_topic", "--image-topic", help="Image topic.")
@setting(ExportSettings, "pose_topic", "--pose-topic", help="Odometry topic.")
@setting(
    ExportSettings,
    "heading_column",
    "--heading-column",
    help="captures.csv column of the headings written as poses (e.g. heading_true).",
)
@setting(
    ExportSettings,
    "period_s",
    "--period-s",
    type=float,
    help="Seconds between frames where the dataset has no t column.",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an existing bag OUT (a bag folder only if it holds a ROS 2 bag's "
    "metadata.yaml), once the new one is complete.",
)
def export_cmd(
    dataset: Path,
    old_out: Path | None,
    out: Path | None,
    storage: str | None,
    overwrite: bool,
    **options,
) -> None:
    """Write DATASET as a robot log (-o OUT): one CompressedImage per capture (the image
    file's bytes) and an Odometry pose at the same stamp (REP-103: yaw = 90 - heading).

    Makes a bag to try `alvimg import` and `alvimg replay` on, or to feed ROS tools.

    \b
      alvimg export datasets/office_grid -o run.mcap
      alvimg import run.mcap --list
    """
    from alvimg.dataset import load_dataset
    from alvimg.errors import AlvimgError
    from alvimg.logs.bags import write_dataset_bag

    out = output_path(out, old_out, "export", old="a second argument OUT")
    settings = ExportSettings(**options)
    if storage is None:
        storage = STORAGE_OF_SUFFIX.get(out.suffix.lower())
        if storage is None:
            raise AlvimgError(
                f"{out}: cannot tell the bag format from the name; end it in .bag, .mcap or "
                f".db3, or pass --storage {'|'.join(STORAGES)}"
            )
    if out.exists() and not overwrite:
        raise AlvimgError(f"{out} exists; pass --overwrite to replace it, or pick another name")
    if out.is_dir() and not (out / "metadata.yaml").is_file():
        raise AlvimgError(f"{out}: a folder that is not a ROS 2 bag; it is never replaced")
    ds = load_dataset(dataset)
    # Written inside a temporary folder beside OUT (so that a ROS 2 bag's files carry OUT's
    # name) and moved into place when complete: a failed export leaves no half bag behind.
    staging = out.parent / f".{out.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        bag = write_dataset_bag(ds, staging / out.name, storage, **dataclasses.asdict(settings))
        if bag.is_dir() and STORAGE_OF_SUFFIX.get(out.suffix.lower()) == storage:
            # A ROS 2 bag is a folder: metadata.yaml and its storage file. OUT named as that
            # file (run.mcap, run.db3) asks for the file itself, which readers open alone.
            (bag,) = bag.glob(f"*{out.suffix}")
        if out.is_dir() and not out.is_symlink():  # a ROS 2 bag folder (checked above)
            shutil.rmtree(out)
        elif out.exists():  # a file (os.replace cannot put a bag folder in its place)
            out.unlink()
        os.replace(bag, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    click.echo(f"{out}: {len(ds)} frames ({storage}) from {ds.name}")
