"""``alvimg poses DATASET``: every capture's pose from the panoramas, with COLMAP."""

from __future__ import annotations

from pathlib import Path

import click

from alvimg.cli.common import (
    NumberType,
    deprecated,
    is_log_source,
    log_import_settings,
    mask_option,
    number,
    projection_options,
    resolve_workers,
    workers_option,
)
from alvimg.poses import EXTRACTORS, MAPPERS, MATCHINGS, ROUTES, PoseSettings
from alvimg.validate import LATITUDE, WORKERS


@click.command("poses")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Output and cache folder [default: ./<dataset name>_poses in the current "
    "directory; nothing is written into the dataset].",
)
@click.option(
    "--route",
    type=click.Choice(ROUTES),
    default=PoseSettings.route,
    show_default=True,
    help="native: COLMAP's EQUIRECTANGULAR camera on the panoramas; rig: COLMAP's "
    "panorama example (12 virtual pinhole views per panorama).",
)
@click.option(
    "--matching",
    type=click.Choice(MATCHINGS),
    default=PoseSettings.matching,
    show_default=True,
    help="auto: exhaustive up to --exhaustive-max captures, else pairs of nearby given "
    "positions (neighbours) or of neighbours in capture order (sequential).",
)
@click.option(
    "--exhaustive-max",
    type=number(PoseSettings, "exhaustive_max"),
    default=PoseSettings.exhaustive_max,
    show_default=True,
    help="Largest dataset that auto matches exhaustively.",
)
@click.option(
    "--neighbours",
    type=number(PoseSettings, "neighbours"),
    default=PoseSettings.neighbours,
    show_default=True,
    help="Nearest captures each capture is matched with (neighbours matching).",
)
@click.option(
    "--overlap",
    "sequential_overlap",
    type=number(PoseSettings, "sequential_overlap"),
    default=PoseSettings.sequential_overlap,
    show_default=True,
    help="Following captures each capture is matched with (sequential matching).",
)
@click.option(
    "--mapper",
    type=click.Choice(MAPPERS),
    default=PoseSettings.mapper,
    show_default=True,
    help="COLMAP's global mapper (GLOMAP) or its incremental one.",
)
@click.option(
    "--extractor",
    type=click.Choice(EXTRACTORS),
    default=PoseSettings.extractor,
    show_default=True,
    help="SIFT of opencv (written into COLMAP's database; ~5x faster) or colmap "
    "(pycolmap's CPU SIFT).",
)
@click.option(
    "--max-features",
    "max_num_features",
    type=number(PoseSettings, "max_num_features"),
    default=PoseSettings.max_num_features,
    show_default=True,
    help="SIFT keypoints per panorama (per virtual view on the rig route).",
)
@click.option(
    "--peak-threshold",
    type=number(PoseSettings, "peak_threshold"),
    default=PoseSettings.peak_threshold,
    show_default=True,
    help="SIFT peak threshold (COLMAP's scale; its default is 0.0067); ~0.0015 "
    "for weakly textured scenes.",
)
@click.option(
    "--spacing",
    "spacing_m",
    type=number(PoseSettings, "spacing_m"),
    default=None,
    help="Without given positions: metres between neighbouring captures (the median "
    "nearest-neighbour distance); without it positions are in those units.",
)
@workers_option("COLMAP threads: N, or 0 or -1 for every core", dest="num_threads")
@click.option(
    "--position-sd",
    "position_sd_m",
    type=number(PoseSettings, "position_sd_m"),
    default=None,
    help="Accuracy of the given positions (sd per axis, metres; e.g. 3 for GPS) where "
    "captures.csv has no position_sd column: the fit to them is then refused only when its "
    "RMSE exceeds what that accuracy explains, not a quarter of the capture spacing.",
)
@mask_option(
    "Mask image (white = use), resized to each panorama, e.g. the camera's own body "
    "(the same as evaluate's --mask)."
)
@click.option(
    "--auto-mask/--no-auto-mask",
    default=True,
    show_default=True,
    help="Mask content that rides with the camera (the operator, a pole, a robot's body: "
    "pixels that stay put while the scene moves; alvimg.bodymask), as evaluate does; written "
    "to --out/body_mask.png where found. Native route only.",
)
@click.option(
    "--lat-band",
    "lat_band_deg",
    type=NumberType(LATITUDE),
    nargs=2,
    default=PoseSettings.lat_band_deg,
    show_default=True,
    metavar="LO HI",
    help="Keep keypoints between these latitudes (degrees), as evaluate's --lat-band.",
)
@click.option(
    "--threads", "old_threads", type=NumberType(WORKERS), default=None, hidden=True, help="Use -j."
)
@click.option(
    "--seed",
    type=number(PoseSettings, "seed"),
    default=PoseSettings.seed,
    show_default=True,
    help="COLMAP's random seed.",
)
@click.option(
    "--allow-partial",
    is_flag=True,
    help="Use a reconstruction that fails the checks (too few captures registered, a fit "
    "to the given positions worse than a quarter of their spacing, captures collapsed onto "
    "each other) with a warning, instead of exit status 2.",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Recompute the alignment and outputs even if a finished result exists "
    "(features, matches and models in the cache are still reused).",
)
@click.option("--force", "old_force", is_flag=True, hidden=True, help="Use --overwrite.")
@projection_options
def poses(
    datasets: tuple[Path, ...],
    out: Path | None,
    overwrite: bool,
    auto_mask: bool,
    old_force: bool,
    old_threads: int | None,
    projection,
    vertical_fov_deg,
    **options,
) -> None:
    """Recover every capture's pose from the panoramas with COLMAP (pycolmap, CPU).

    The result is put into the dataset's frame (gravity from the upright panoramas and the
    floor plane, then a 2-D similarity to the positions in captures.csv; without positions the
    first capture is the origin and the home's heading the reference). Writes poses.csv,
    sparse/0 (COLMAP binary model), poses.png, report.json and settings.json to --out. Rerunning
    resumes from the features, matches and models kept in --out/work.

    Several datasets (alvimg poses A B ...) are reconstructed jointly, in one frame (the first
    one's): --out [default ./A+B_poses] then also holds <name>/poses.csv for each, with its own
    ids; ids that coincide between datasets are different captures. evaluate B --homes-from A
    --poses colmap uses them.
    """
    import json

    from alvimg.dataset import load_dataset
    from alvimg.poses import cached_poses, check_quality, default_out_dir, run_poses
    from alvimg.poses.joint import joint_out_dir, masked_joint, run_joint_poses
    from alvimg.poses.stage import with_body_mask

    if old_threads is not None:
        deprecated("--threads", "-j/--workers")
        options["num_threads"] = old_threads
    options["num_threads"] = resolve_workers(options["num_threads"], every_core=-1)
    if old_force:
        deprecated("--force", "--overwrite")
        overwrite = True
    settings = PoseSettings(**options)
    if len(datasets) == 1:
        (dataset,) = datasets
        imported = log_import_settings(dataset, projection, vertical_fov_deg)
        if imported or is_log_source(dataset):  # a robot log: imported once, into --out
            from alvimg.logs import as_dataset

            out = out if out is not None else Path(f"{dataset.stem}_poses")
            datasets = (as_dataset(dataset, out / "imports", imported),)
    loaded = [load_dataset(d) for d in datasets]
    if len(loaded) > 1:
        out = out if out is not None else joint_out_dir(loaded)
        _say_masked(masked_joint(loaded, out, settings, auto_mask)[2], out)
        result, paths = run_joint_poses(loaded, out, settings, force=overwrite, auto_mask=auto_mask)
        if result is None:
            click.echo(f"up to date: {out / 'poses.csv'} (use --overwrite to redo the alignment)")
        _summary(json.loads((out / "report.json").read_text(encoding="utf-8")), out)
        click.echo("in one frame: " + ", ".join(str(p) for p in paths))
        return
    ds = loaded[0]
    out = out if out is not None else default_out_dir(ds)
    if auto_mask and settings.route == "native":
        settings, body = with_body_mask(ds, settings, out)
        _say_masked(body, out)
    if not overwrite and cached_poses(ds, out, settings) is not None:
        click.echo(f"up to date: {out / 'poses.csv'} (use --overwrite to redo the alignment)")
        report = json.loads((out / "report.json").read_text(encoding="utf-8"))
        check_quality(report, settings, out)
    else:
        report = run_poses(ds, out, settings).report
    _summary(report, out)


def _say_masked(body, out: Path) -> None:
    if body is not None and body.found:
        click.echo(
            f"camera-riding content masked: {100 * body.fraction:.1f}% of the frame "
            f"({out / 'body_mask.png'})"
        )


def _summary(report: dict, out: Path) -> None:
    n, reg = report["captures"], report["registered"]
    t = report["timing_s"]["total_s"]
    click.echo(
        f"{reg}/{n} captures registered ({report['route']} route, {report['matching']} "
        f"matching, {report['mapper']} mapper) in {t:.0f} s; mean reprojection error "
        f"{report['reproj_error_px_mean']:.2f} px"
    )
    align = report["alignment"]
    if "given_positions" in report:
        g = report["given_positions"]
        click.echo(
            f"fit to {g['n']} given positions: RMSE {g['rmse_m'] * 1000:.1f} mm, max "
            f"{g['max_error_m'] * 1000:.1f} mm"
        )
    else:
        unit = "metres" if align.get("scale_known") else "units of the capture spacing"
        click.echo(f"no given positions: first capture at the origin, positions in {unit}")
    if "given_headings" in report:
        h = report["given_headings"]
        click.echo(
            f"headings vs captures.csv {h.get('source', '')}: median "
            f"{h['median_diff_deg']:.2f}°, max {h['max_diff_deg']:.2f}°"
        )
    quality = report.get("quality") or {}
    for group in quality.get("same_spot", []):
        deg = [
            v
            for k, v in quality.get("parallax_deg", {}).items()
            if set(k.split(" ")) <= set(group) and v is not None
        ]
        click.echo(
            f"same spot (standing still, left out of scoring): {' = '.join(group)} (median "
            f"parallax {max(deg):.2f} deg)"
            if deg
            else f"same spot (standing still, left out of scoring): {' = '.join(group)}"
        )
    if report["other_models"]:
        click.echo(
            f"warning: {len(report['other_models'])} smaller model(s) left out: "
            + "; ".join(
                f"{len(o['ids'])} captures ({', '.join(o['ids'][:5])})"
                for o in report["other_models"]
            ),
            err=True,
        )
    if report["unregistered"]:
        ids = report["unregistered"]
        click.echo(
            f"warning: not registered: {', '.join(ids[:20])}{' ...' if len(ids) > 20 else ''}",
            err=True,
        )
    click.echo(f"wrote {out / 'poses.csv'}, {out / 'sparse' / '0'}, {out / 'poses.png'}")
