"""``alvimg import SOURCE OUT``: a robot log to a dataset folder; ``--list`` shows its streams."""

from __future__ import annotations

from pathlib import Path

import click

from alvimg.cli.common import number, output_path
from alvimg.conventions import PROJECTIONS
from alvimg.logs.common import PAIRINGS, ImportSettings
from alvimg.logs.headings import FORWARD_AXES, MAGNETOMETER_FRAMES

_S = ImportSettings()


@click.command("import")
@click.argument("source", type=click.Path(exists=True, path_type=Path))
@click.argument("old_out", metavar="[OUT]", type=click.Path(path_type=Path), required=False)
@click.option(
    "-o",
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The new dataset folder (a second argument OUT still works, deprecated).",
)
@click.option("--list", "list_only", is_flag=True, help="List the log's topics/streams and exit.")
@click.option("--image-topic", help="ROS image topic (default: the only one).")
@click.option("--heading-topic", help="ROS Imu/MagneticField/Odometry/PoseStamped topic.")
@click.option("--position-topic", help="ROS Odometry/PoseStamped topic.")
@click.option(
    "--pairing",
    type=click.Choice(PAIRINGS),
    default=_S.pairing,
    show_default=True,
    help="How poses are paired with image stamps.",
)
@click.option(
    "--tolerance",
    "tolerance_s",
    type=number(ImportSettings, "tolerance_s"),
    default=_S.tolerance_s,
    show_default=True,
    help="Seconds between an image and its nearest pose sample, at most.",
)
@click.option(
    "--every-s",
    type=number(ImportSettings, "every_s"),
    default=_S.every_s,
    show_default=True,
    help="Keep a frame at most every this many seconds.",
)
@click.option(
    "--every-m",
    type=number(ImportSettings, "every_m"),
    default=_S.every_m,
    show_default=True,
    help="Keep a frame after this many metres travelled.",
)
@click.option(
    "--heading-offset",
    "heading_offset_deg",
    type=number(ImportSettings, "heading_offset_deg"),
    default=_S.heading_offset_deg,
    show_default=True,
    help="Camera forward relative to body forward, degrees clockwise.",
)
@click.option(
    "--forward-axis",
    type=click.Choice(FORWARD_AXES),
    default=_S.forward_axis,
    show_default=True,
    help="Pose body axis facing forward: x (REP-103) or z (camera optical frame).",
)
@click.option(
    "--magnetometer-frame",
    type=click.Choice(MAGNETOMETER_FRAMES),
    default=_S.magnetometer_frame,
    show_default=True,
    help="Axes of MagneticField messages.",
)
@click.option(
    "--declination",
    "declination_deg",
    type=number(ImportSettings, "declination_deg"),
    default=_S.declination_deg,
    show_default=True,
    help="Magnetic declination in degrees (east positive).",
)
@click.option(
    "--bob-heading-zero",
    "bob_heading_zero_deg",
    type=number(ImportSettings, "bob_heading_zero_deg"),
    default=_S.bob_heading_zero_deg,
    show_default=True,
    help="Compass bearing a bob_robotics heading of 0 faces (bob_robotics' routes: 0, north).",
)
@click.option(
    "--bob-heading-clockwise/--bob-heading-ccw",
    default=_S.bob_heading_clockwise,
    show_default=True,
    help="Direction in which bob_robotics headings grow.",
)
@click.option(
    "--projection",
    type=click.Choice(PROJECTIONS),
    default=_S.projection,
    show_default=True,
    help="Panorama projection.",
)
@click.option(
    "--vertical-fov",
    "vertical_fov_deg",
    type=number(ImportSettings, "vertical_fov_deg"),
    nargs=2,
    default=None,
    metavar="LO HI",
    help="Latitude of the bottom and top image edges, degrees.",
)
def import_cmd(
    source: Path, old_out: Path | None, out: Path | None, list_only: bool, **options
) -> None:
    """Import a robot log SOURCE into a new dataset folder (-o OUT).

    SOURCE is a ROS 1 .bag, a ROS 2 bag (folder, .db3 or .mcap), a bob_robotics
    ImageDatabase folder, or a TUM or EuRoC sequence folder. Headings follow REP-103
    (heading = 90 - yaw, clockwise from north).

    \b
      alvimg import run.bag --list
      alvimg import run.bag -o datasets/run --heading-topic /imu --every-m 0.5
    """
    from alvimg.logs import ImportSettings, import_source, list_topics

    if list_only:
        topics = list_topics(source)
        for topic in topics:
            click.echo(f"{topic.name}\t{topic.msgtype}\t{topic.count}\t{topic.role or '-'}")
        if not any(topic.count for topic in topics):
            click.echo(
                f"{source}: no messages"
                + (f" ({len(topics)} stream(s), all empty)" if topics else " and no streams")
            )
        return
    out = output_path(out, old_out, "import (without --list)", old="a second argument OUT")
    if not options["vertical_fov_deg"]:
        options["vertical_fov_deg"] = None
    path = import_source(source, out, ImportSettings(**options))
    from alvimg.dataset import load_dataset

    ds = load_dataset(path)
    click.echo(
        f"{path}: {len(ds)} frames, {int(ds.has_heading.sum())} with heading, "
        f"{int(ds.has_positions.sum())} with position"
    )
