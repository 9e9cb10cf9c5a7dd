"""``alvimg evaluate``: score ALV homing over a dataset of panoramas.

Each option's parameter is named after the settings field it fills (``EvaluateSettings``, its
``FeatureSettings``, ``MatchSettings``, ``AlignSettings`` and ``ScoreSettings``), with the
library's defaults and choices, and the command builds the settings with ``Settings(**options)``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from alvimg.align import ALIGN_MODES
from alvimg.cli.common import (
    is_log_source,
    log_import_settings,
    mask_option,
    number,
    projection_options,
    resolve_workers,
    take,
    workers_option,
)
from alvimg.cross_conditions import run_cross_conditions
from alvimg.evaluate import (
    EVALUATE_ALIGNMENT,
    EVALUATE_FEATURES,
    EVALUATE_MATCHING,
    EvaluateSettings,
    default_out_dir,
    poses_cache_folder,
    run_evaluate,
)
from alvimg.features import FeatureSettings
from alvimg.geometry.settings import AlignSettings
from alvimg.homing import METHOD_INFO, METHODS
from alvimg.pairs.matching import MatchSettings
from alvimg.pairs.select import SelectionSettings, read_home_ids
from alvimg.scoring import ScoreSettings
from alvimg.store import cache_root
from alvimg.summary import summary_text

_E, _F, _M, _S = EvaluateSettings(), EVALUATE_FEATURES, EVALUATE_MATCHING, ScoreSettings()


def _poses(ctx, param, value):
    return value if value in ("given", "colmap") else str(Path(value))


def _homes(ctx, param, value):
    return read_home_ids(value) if value else ()


@click.command("evaluate")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Output folder [default: ./<dataset name>_eval].",
)
@click.option(
    "--cache",
    type=click.Path(path_type=Path),
    default=None,
    help="Stage cache [default: the user cache folder, ~/.cache/alvimg, shared by every "
    "output folder: keyed on content]; reruns skip finished work.",
)
@click.option(
    "--align",
    type=click.Choice(ALIGN_MODES),
    default=_E.align,
    show_default=True,
    help="How current and home views are rotated into one frame: both = the heading "
    "column as a prior, each pair's own rotation where its images determine it (features "
    "without a heading column); compass = the heading column, strictly.",
)
@click.option(
    "--method",
    type=click.Choice(tuple(METHODS)),
    default=_E.method,
    show_default=True,
    help="Headline homing method (scored with --methods), one of: "
    + "; ".join(f"{k} ({v.summary})" for k, v in METHOD_INFO.items())
    + ".",
)
@click.option(
    "--methods",
    default=",".join(_E.methods),
    show_default=True,
    help="Methods scored side by side: comma-separated names, 'default' or 'all' (adds "
    "the holistic min_warping and warping_1d, which read the images: slower). Known: "
    + ", ".join(METHODS)
    + ".",
)
@click.option("--home", default=None, help="Score one home capture id [default: every capture].")
@click.option(
    "--max-pair-distance",
    "max_distance_m",
    type=number(SelectionSettings, "max_distance_m"),
    default=None,
    help="Score only pairs at most this far apart (metres, on the --poses positions; a "
    "KD-tree): the work grows with the pairs, not the square of the captures.",
)
@click.option(
    "--home-every",
    type=number(SelectionSettings, "home_every"),
    default=None,
    help="Homes are every K-th capture (0, K, 2K, ... in captures.csv order).",
)
@click.option(
    "--homes",
    default=None,
    callback=_homes,
    help="Homes by id: ID,ID,... or a file of ids, one a line (with --home-every: both).",
)
@click.option(
    "--window-s",
    type=number(SelectionSettings, "window_s"),
    default=None,
    help="Score only current views whose t is within this many seconds of the home's.",
)
@click.option(
    "--window-m",
    type=number(SelectionSettings, "window_m"),
    default=None,
    help="Score only current views within this path length (metres, along the captures in "
    "order) of the home.",
)
@click.option(
    "--poses",
    default=_E.poses,
    show_default=True,
    callback=_poses,
    help="Truth for scoring: given (captures.csv), colmap, or a poses.csv path.",
)
@click.option("--field-home", default=None, help="Home drawn in the vector-field figure.")
@click.option(
    "--max-features",
    type=number(FeatureSettings, "max_features"),
    default=_F.max_features,
    show_default=True,
    help="Strongest SIFT keypoints kept per panorama (0 = all).",
)
@click.option(
    "--contrast-threshold",
    type=number(FeatureSettings, "contrast_threshold"),
    default=_F.contrast_threshold,
    show_default=True,
    help="SIFT contrast threshold.",
)
@click.option(
    "--first-octave",
    type=number(FeatureSettings, "first_octave"),
    default=_F.first_octave,
    show_default=True,
    help="SIFT's first octave: -1 = 2x-upsampled (finest keypoints), 0 = the image's "
    "own resolution (about 3x faster, fewer and coarser keypoints).",
)
@click.option(
    "--root-sift/--no-root-sift",
    default=_F.root_sift,
    show_default=True,
    help="RootSIFT descriptors.",
)
@click.option(
    "--lat-band",
    "lat_band_deg",
    type=number(FeatureSettings, "lat_band_deg"),
    nargs=2,
    default=_F.lat_band_deg,
    show_default=True,
    metavar="LO HI",
    help="Keep keypoints between these latitudes (degrees).",
)
@mask_option("Mask image (white = use), e.g. to hide the robot.")
@click.option(
    "--max-width",
    type=number(FeatureSettings, "max_width"),
    default=_F.max_width,
    show_default=True,
    help="Working width: wider panoramas are downscaled to it while decoding (bounds memory).",
)
@click.option(
    "--auto-mask/--no-auto-mask",
    default=_F.auto_mask,
    show_default=True,
    help="Automatic masks: the black band a 360 camera leaves at the top or bottom "
    "(tripod, robot), and content that rides with the camera (its operator, a pole, the "
    "robot's body: pixels that stay put while the scene moves), found over the dataset and "
    "written to <out>/body_mask.png.",
)
@click.option(
    "--guided/--no-guided",
    default=_E.alignment.guided,
    show_default=True,
    help="Where the heading column is filled, pairs that fail to verify are matched again "
    "with a looser ratio and verified under the compass rotation (also with --align "
    "features: the yaw is then the features' own, searched near the compass).",
)
@click.option(
    "--guided-below",
    type=number(AlignSettings, "guided_below"),
    default=_E.alignment.guided_below,
    show_default=True,
    help="Where the heading column is filled, pairs verified on fewer inliers than this are "
    "also matched at --guided-ratio and verified under the compass; the guided estimate "
    "replaces theirs when it agrees on the yaw and has 1.25x the inliers (0 = off).",
)
@click.option(
    "--guided-ratio",
    type=number(AlignSettings, "guided_ratio"),
    default=_E.alignment.guided_ratio,
    show_default=True,
    help="Lowe ratio of the compass-guided matching pass.",
)
@click.option(
    "--match-features",
    "match_max_features",  # MatchSettings.max_features (FeatureSettings has one too)
    type=number(MatchSettings, "max_features"),
    default=_M.max_features,
    show_default=True,
    help="Strongest keypoints per image used for matching (0 = all).",
)
@click.option(
    "--ratio",
    type=number(MatchSettings, "ratio"),
    default=_M.ratio,
    show_default=True,
    help="Lowe ratio test threshold.",
)
@click.option(
    "--rr-step",
    "rr_step_m",
    type=number(ScoreSettings, "rr_step_m"),
    default=_S.rr_step_m,
    show_default=True,
    help="Return-ratio agent step (m); 0 = half the capture spacing.",
)
@click.option(
    "--rr-radius",
    "rr_radius_m",
    type=number(ScoreSettings, "rr_radius_m"),
    default=_S.rr_radius_m,
    show_default=True,
    help="Return-ratio success radius (m); 0 = half the capture spacing.",
)
@click.option(
    "--rr-limit",
    type=number(ScoreSettings, "rr_limit"),
    default=_S.rr_limit,
    show_default=True,
    help="Return-ratio path limit, in multiples of the start's distance to home.",
)
@click.option(
    "--homes-from",
    type=click.Path(path_type=Path),
    multiple=True,
    help="Take the homes (snapshots) from this dataset and the current views from SOURCE "
    "(same frame; paired by id, else by position within --same-spot). Repeat it to cross "
    "every dataset named with every other: a condition x condition table in <out>.",
)
@click.option(
    "--same-spot",
    "same_spot_m",
    type=number(EvaluateSettings, "same_spot_m"),
    default=_E.same_spot_m,
    show_default=True,
    help="Metres: --homes-from pairing tolerance; a home and a current view closer than this "
    "are left out (no true bearing).",
)
@workers_option()
@click.option(
    "--scheduler",
    default=None,
    help="Run features and matching on Dask: 'local' (a LocalCluster of --workers) or "
    "tcp://HOST:8786 (workers need the dataset and --out at the same paths).",
)
@projection_options
@click.option(
    "--figures/--no-figures",
    default=_E.figures,
    show_default=True,
    help="Draw the figures and write report.md.",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an earlier run in --out made of other inputs or settings (without it, "
    "that is an error; the same run again resumes).",
)
def evaluate(
    source,
    out,
    cache,
    homes_from,
    workers,
    scheduler,
    match_max_features,
    projection,
    vertical_fov_deg,
    overwrite,
    **options,
):
    """Score homing over SOURCE: a dataset folder (captures.csv), or GPano photos.

    Every capture is a home in turn (or --home ID); the homing direction at every other
    capture is compared with the true direction. Writes pairs.csv, metrics.json, report.md
    and figures to --out and prints a summary.
    """
    features = replace(EVALUATE_FEATURES, **take(options, FeatureSettings))
    matching = replace(
        EVALUATE_MATCHING, max_features=match_max_features, **take(options, MatchSettings)
    )
    alignment = replace(EVALUATE_ALIGNMENT, **take(options, AlignSettings))
    score = ScoreSettings(**take(options, ScoreSettings))
    selection = SelectionSettings(**take(options, SelectionSettings))
    options["methods"] = (options["methods"],)
    settings = EvaluateSettings(
        features=features,
        matching=matching,
        alignment=alignment,
        score=score,
        selection=selection,
        **options,
    )
    workers = resolve_workers(workers)
    src = list(source) if len(source) > 1 else source[0]
    imported = log_import_settings(source[0], projection, vertical_fov_deg)
    if len(source) == 1 and (imported or is_log_source(src)):  # a log: imported once, cached
        from alvimg.logs import as_dataset

        out = out or default_out_dir(Path(src).stem)
        src = as_dataset(src, cache_root(cache) / "imports", imported)
    if len(homes_from) > 1:
        table = run_cross_conditions(
            [src, *homes_from],
            settings,
            out_dir=out,
            cache_dir=cache,
            workers=workers,
            overwrite=overwrite,
        )
        click.echo(table.text())
        click.echo(f"wrote {table.out_dir}/conditions.md, conditions.json")
        return
    if homes_from:
        settings = replace(settings, homes_from=str(homes_from[0]))
    if settings.poses == "colmap":
        _say_if_colmap_runs(src, settings.homes_from, cache)
    backend = None
    if scheduler is not None:
        from alvimg.parallel import make_backend

        backend = make_backend(scheduler, workers)
    try:
        result = run_evaluate(
            src,
            settings,
            out_dir=out,
            cache_dir=cache,
            workers=workers,
            executor=backend.executor() if backend is not None else None,
            overwrite=overwrite,
        )
    finally:
        if backend is not None:
            backend.close()
    click.echo(summary_text(result.metrics))
    click.echo(
        f"wrote {result.out_dir}/"
        + ("report.md, " if result.report else "")
        + "pairs.csv, metrics.json"
    )


def _say_if_colmap_runs(source, homes_from, cache) -> None:
    """One line before ``--poses colmap`` starts COLMAP (minutes), where no earlier ``alvimg
    poses`` run or cached result has the poses (with ``homes_from``: the joint poses of the
    homes' dataset and this one)."""
    from alvimg.errors import AlvimgError
    from alvimg.loading import open_source
    from alvimg.poses import find_joint_poses, find_poses

    try:
        dataset = open_source(source)
        if homes_from is None:
            roots = [dataset.root]
            found = find_poses(dataset.root, poses_cache_folder(cache_root(cache), roots))
        else:
            roots = [open_source(homes_from).root, dataset.root]
            found = find_joint_poses(roots, poses_cache_folder(cache_root(cache), roots))
    except AlvimgError:  # not a dataset folder COLMAP can run on: evaluate itself says so
        return
    if found is None:
        what = (
            "joint poses of " + " and ".join(r.name for r in roots)
            if homes_from
            else (f"poses of {dataset.name}")
        )
        click.echo(
            f"--poses colmap: no {what} yet; running COLMAP first (minutes; "
            f"`alvimg poses {' '.join(str(r) for r in roots)}` does this step on its own)",
            err=True,
        )
