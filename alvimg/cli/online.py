"""``alvimg home SNAPSHOT CURRENT`` (one homing direction) and ``alvimg replay SOURCE``."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import click

from alvimg.cli.common import (
    NumberType,
    deprecated,
    log_import_settings,
    number,
    projection_options,
    resolve_workers,
    setting,
    vertical_fov_option,
    workers_option,
)
from alvimg.conventions import PROJECTIONS, Projection
from alvimg.features import FeatureSettings
from alvimg.homing import METHOD_INFO
from alvimg.online import ONLINE_ALIGN, OnlineSettings
from alvimg.validate import DEGREES


def _settings(method: str, align: str, max_width: int | None = None, **features):
    if max_width is not None:
        features["max_width"] = max_width
    base = OnlineSettings(method=method, align=align)
    return replace(base, features=replace(base.features, **features))


def _common(f):
    f = setting(
        OnlineSettings,
        "align",
        "--align",
        type=click.Choice(ONLINE_ALIGN),
        help="How the two views are turned into one frame: compass (both "
        "headings given), features (RANSAC rotation of matched SIFT "
        "bearings), visual (image-difference compass) or none; auto = "
        "compass when both headings are known, else features.",
    )(f)
    f = setting(
        OnlineSettings,
        "method",
        "--method",
        type=click.Choice(tuple(METHOD_INFO)),
        help="Homing method, one of: "
        + "; ".join(f"{k} ({v.summary})" for k, v in METHOD_INFO.items())
        + ".",
    )(f)
    return f


@click.command("home")
@click.argument("snapshot", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.argument("current", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "--heading",
    "heading_deg",
    type=NumberType(DEGREES),
    default=None,
    help="Compass heading of CURRENT's centre column, degrees.",
)
@click.option(
    "--home-heading",
    "home_heading_deg",
    type=NumberType(DEGREES),
    default=None,
    help="Compass heading of SNAPSHOT's centre column, degrees.",
)
@click.option(
    "--projection",
    type=click.Choice(PROJECTIONS),
    default=Projection().kind,
    show_default=True,
    help="Projection of both panoramas.",
)
@vertical_fov_option(
    "Latitude of the bottom and top image edges, degrees "
    f"[default: {' '.join(f'{a:g}' for a in Projection().vertical_fov_deg)}; needed for "
    "cylindrical]."
)
@click.option(
    "--max-width",
    type=number(FeatureSettings, "max_width"),
    default=None,
    help="Working width: wider panoramas are downscaled to it while decoding, which bounds "
    f"memory [default: {FeatureSettings.max_width}].",
)
@click.option(
    "--mask",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Mask image (white = use), e.g. the body_mask.png evaluate wrote for this camera.",
)
@click.option(
    "--auto-mask/--no-auto-mask",
    default=FeatureSettings.auto_mask,
    show_default=True,
    help="Automatic masks: black bands; content riding with the camera needs a sequence "
    "(the online agent, evaluate), not two frames: pass its body_mask.png with --mask.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@_common
def home(
    snapshot: Path,
    current: Path,
    heading_deg,
    home_heading_deg,
    projection,
    vertical_fov_deg,
    max_width,
    mask,
    auto_mask: bool,
    as_json: bool,
    method: str,
    align: str,
) -> None:
    """The homing direction from CURRENT towards the place SNAPSHOT was taken.

    Prints one line: the bearing in the world frame (needs a heading) and in the robot frame
    (clockwise from straight ahead), |ALV| for the ALV methods, how far CURRENT is turned
    from SNAPSHOT, the alignment and its confidence; or "no direction" and why (e.g. no
    parallax: the two views were taken at one place).
    """
    import numpy as np

    from alvimg.conventions import Projection
    from alvimg.online import HomingAgent
    from alvimg.utils import to_json

    def rad(deg):  # checked by the option's rule (finite, within +-1e5 degrees)
        return None if deg is None else float(np.deg2rad(deg))

    fov = tuple(vertical_fov_deg) if vertical_fov_deg else Projection().vertical_fov_deg
    agent = HomingAgent(
        snapshot,
        rad(home_heading_deg),
        Projection(projection, fov),
        _settings(
            method, align, max_width, mask=str(mask.resolve()) if mask else "", auto_mask=auto_mask
        ),
    )
    result = agent.home_direction(current, rad(heading_deg))
    # to_json writes NaN as null: "NaN" is not JSON.
    click.echo(to_json(result.to_json(), indent=None) if as_json else result.line())


@click.command("replay")
@click.argument("source", type=click.Path(exists=True, path_type=Path))
@click.option(
    "--home",
    "home_frame",
    default=None,
    help="Home frame: capture id or index (default: dataset home, else frame 0).",
)
@click.option(
    "-o",
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Output folder (default ./<source name>_replay).",
)
@click.option(
    "--cache",
    "cache_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Import and feature cache [default: the user cache folder, ~/.cache/alvimg].",
)
@click.option(
    "--no-headings", is_flag=True, help="Ignore the log's headings (align by features instead)."
)
@click.option("--no-figures", is_flag=True, help="Skip the figure (homing.png).")
@click.option("--no-plot", "old_no_plot", is_flag=True, hidden=True, help="Use --no-figures.")
@projection_options
@workers_option("Processes for feature extraction: N, or 0 or -1 for every core")
@_common
def replay(
    source: Path,
    home_frame,
    out_dir,
    cache_dir,
    no_headings: bool,
    no_figures: bool,
    old_no_plot: bool,
    projection,
    vertical_fov_deg,
    workers,
    method: str,
    align: str,
) -> None:
    """Run the online homing agent along a whole log SOURCE (dataset folder, bag, bob
    database, TUM or EuRoC folder) and write homing.csv and homing.png."""
    from alvimg.replay import replay as run_replay

    if old_no_plot:
        deprecated("--no-plot", "--no-figures")
        no_figures = True
    out_dir = out_dir or Path(f"{source.stem if source.is_file() else source.name}_replay")
    result = run_replay(
        source,
        home_frame,
        out_dir,
        _settings(method, align),
        cache_dir,
        use_headings=not no_headings,
        workers=resolve_workers(workers),
        plot=not no_figures,
        import_settings=log_import_settings(source, projection, vertical_fov_deg),
    )
    summary = f"{result.csv_path}: {result.n_frames} frames homed to {result.home_id}"
    if not math.isnan(result.mean_error_deg):  # the log has positions
        summary += (
            f"; angular error mean {result.mean_error_deg:.1f}°, "
            f"median {result.median_error_deg:.1f}°"
        )
    if result.n_no_direction:
        summary += f"; no direction at {result.n_no_direction} frame(s) (alignment abstained)"
    click.echo(summary)
    if result.plot_path:
        click.echo(f"plot: {result.plot_path}")
