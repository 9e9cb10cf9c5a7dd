"""``alvimg export DATASET OUT``: a dataset folder written as a ROS bag (the inverse of import)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import click

from alvimg.logs.bags import STORAGES

# The bag format a suffix asks for; a name without one of these needs --storage.
STORAGE_OF_SUFFIX = {".bag": "ros1", ".mcap": "mcap", ".db3": "sqlite3"}


@click.command("export")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--storage",
    type=click.Choice(STORAGES),
    default=None,
    help="Bag format (default from OUT's suffix: .bag ros1, .mcap mcap, .db3 sqlite3).",
)
@click.option("--image-topic", default="/camera/image", show_default=True, help="Image topic.")
@click.option("--pose-topic", default="/odom", show_default=True, help="Odometry topic.")
@click.option(
    "--heading-column",
    default="heading",
    show_default=True,
    help="captures.csv column of the headings written as poses (e.g. heading_true).",
)
@click.option(
    "--period-s",
    type=float,
    default=0.1,
    show_default=True,
    help="Seconds between frames where the dataset has no t column.",
)
def export_cmd(dataset: Path, out: Path, storage: str | None, **options) -> None:
    """Write DATASET as a robot log OUT: one CompressedImage per capture (the image file's
    bytes) and an Odometry pose at the same stamp (REP-103: yaw = 90 - heading).

    Makes a bag to try `alvimg import` and `alvimg replay` on, or to feed ROS tools.

    \b
      alvimg export datasets/office_grid run.mcap
      alvimg import run.mcap --list
    """
    from alvimg.dataset import load_dataset
    from alvimg.errors import AlvimgError
    from alvimg.logs.bags import write_dataset_bag

    if storage is None:
        storage = STORAGE_OF_SUFFIX.get(out.suffix.lower())
        if storage is None:
            raise AlvimgError(
                f"{out}: cannot tell the bag format from the name; end it in .bag, .mcap or "
                f".db3, or pass --storage {'|'.join(STORAGES)}"
            )
    if out.exists():
        raise AlvimgError(f"{out} exists; a bag is never overwritten (remove it or pick a name)")
    ds = load_dataset(dataset)
    # Written inside a temporary folder beside OUT (so that a ROS 2 bag's files carry OUT's
    # name) and moved into place when complete: a failed export leaves no half bag behind.
    staging = out.parent / f".{out.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        write_dataset_bag(ds, staging / out.name, storage, **options)
        os.replace(staging / out.name, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    click.echo(f"{out}: {len(ds)} frames ({storage}) from {ds.name}")
