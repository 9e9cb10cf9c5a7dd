"""Replay a log: a :class:`~alvimg.online.HomingAgent` with a fixed home frame along every
frame of a log or dataset, scored against the positions where the log has them; writes
``homing.csv``, ``homing.png`` and ``replay.json``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from alvimg.bodymask import apply_body_mask, panorama_size
from alvimg.conventions import angular_error, compass_from_xy, xy_from_compass
from alvimg.errors import AlvimgError
from alvimg.online import HomeDirection, HomingAgent, OnlineSettings, grey_image
from alvimg.store import cache_root
from alvimg.utils import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    csv_cell,
    csv_text,
    logger,
    progress,
)

REPLAY_COLUMNS = (
    "id",
    "t",
    "x",
    "y",
    "heading",
    "bearing_world",
    "bearing_robot",
    "alv_length",
    "align",
    "confidence",
    "delta",
    "n_features",
    "n_matches",
    "n_inliers",
    "true_bearing",
    "error",
)


@dataclass
class ReplayResult:
    """What :func:`replay` wrote and its headline numbers."""

    csv_path: Path  # homing.csv: one row per frame
    plot_path: Path | None  # homing.png; None with plot=False
    n_frames: int  # frames homed (frames whose features failed are skipped)
    home_id: str  # capture id of the home frame
    mean_error_deg: float  # angular error against the true bearing to home; NaN without positions
    median_error_deg: float  # the same, median
    mean_seconds: float  # per frame, features included (cached features make this small)
    n_no_direction: int = 0  # frames where the agent gave no direction (alignment abstained)


def replay(
    source,
    home: str | int | None,
    out_dir,
    settings: OnlineSettings | None = None,
    cache_dir=None,
    use_headings: bool = True,
    workers: int | None = None,
    plot: bool = True,
    import_settings=None,
) -> ReplayResult:
    """Run a :class:`HomingAgent` along a log (or dataset) with a fixed home frame.

    Parameters
    ----------
    source : path
        A dataset folder or any log :func:`alvimg.logs.import_source` reads (imported into
        ``cache_dir`` once).
    home : str, int or None
        The home frame's capture id, or its index; None = the dataset's ``home`` key, or the
        first frame.
    out_dir : path
        Where ``homing.csv``, ``homing.png`` and ``replay.json`` go.
    settings : OnlineSettings, optional
        The agent's settings.
    cache_dir : path, optional
        Import and feature cache (default :func:`alvimg.store.cache_root`).
    use_headings : bool
        Pass the log's headings to the agent (so ``auto`` aligns by compass).
    workers : int, optional
        Processes for the feature extraction.
    plot : bool
        Also draw ``homing.png``.
    import_settings : alvimg.logs.ImportSettings, optional
        How a log is imported (default settings otherwise).

    Returns
    -------
    ReplayResult
        The angular error is against the true bearing to home from the positions, where the
        log has them (NaN elsewhere).
    """
    from alvimg.dataset import load_dataset
    from alvimg.features import extract_dataset_features
    from alvimg.logs import as_dataset
    from alvimg.utils import remove_stale_temporaries

    settings = settings or OnlineSettings()
    out_dir = Path(out_dir)
    cache_dir = cache_root(cache_dir)
    remove_stale_temporaries(out_dir, cache_dir)
    ds = load_dataset(as_dataset(source, cache_dir / "imports", import_settings))
    h = _home_index(ds, home)
    # The settings for the log's panorama width (SIFT's octaves: OnlineSettings.for_width).
    settings = settings.for_width(panorama_size(ds, settings.features.max_width)[0])
    # Camera-riding content, found over the whole log (out_dir/body_mask.png where found).
    features, _ = apply_body_mask(ds, settings.features, out_dir, cache_dir)
    settings = replace(settings, features=features)
    feats, problems = extract_dataset_features(ds, settings.features, cache_dir, workers=workers)
    if h in problems:
        raise AlvimgError(f"home frame {ds.ids[h]}: {problems[h]}")
    for i, msg in sorted(problems.items()):
        logger.warning("skipped %s: %s", ds.ids[i], msg)
    headings = np.deg2rad(ds.heading_deg) if use_headings else np.full(len(ds), np.nan)
    agent = HomingAgent(ds.image_path(h), headings[h], ds.projection, settings, feats[h])

    results = _walk(agent, ds, feats, headings, h)
    _write_csv(out_dir / "homing.csv", [_replay_row(ds, *r) for r in results])
    plot_path = _plot_replay(out_dir / "homing.png", ds, h, results) if plot else None
    result = _summary(out_dir / "homing.csv", plot_path, ds.ids[h], h, results)
    atomic_write_json(
        out_dir / "replay.json",
        {
            "source": str(source),
            "dataset": str(ds.root),
            "home": ds.ids[h],
            "use_headings": use_headings,
            "settings": asdict(settings),
            "result": asdict(result),
        },
    )
    return result


def _home_index(ds, home: str | int | None) -> int:
    """The home frame's index: by id, by index (negative from the end), or the dataset's
    ``home`` key (else the first frame) for None."""
    if home is None:
        return ds.index(ds.meta.home) if ds.meta.home else 0
    if isinstance(home, int) or (
        isinstance(home, str) and home.lstrip("-").isdigit() and home not in ds.ids
    ):
        h = int(home)
        if not -len(ds) <= h < len(ds):
            raise AlvimgError(f"--home {home}: the log has {len(ds)} frames")
        return h % len(ds)
    return ds.index(str(home))


def _walk(agent, ds, feats, headings, h: int) -> list[tuple]:
    """``(frame, HomeDirection, true bearing, error)`` of every frame with features; the
    truth from the positions where both are known (NaN elsewhere)."""
    xy = ds.positions_xy
    results = []
    for i in progress(range(len(ds)), total=len(ds), desc="replay"):
        if feats[i] is None:
            continue
        path = ds.image_path(i)
        r = agent.home_direction_from_features(
            feats[i], headings[i], grey=lambda p=path: grey_image(p, ds.projection)[0]
        )
        truth = np.nan
        if i != h and np.isfinite(xy[[i, h]]).all():
            d = xy[h] - xy[i]
            truth = float(compass_from_xy(d[0], d[1]))
        err = float(angular_error(r.bearing_world_rad, truth)) if np.isfinite(truth) else np.nan
        results.append((i, r, truth, err))
    return results


def _summary(csv_path, plot_path, home_id: str, h: int, results) -> ReplayResult:
    errors = np.array([e for *_, e in results], dtype=float)
    finite = errors[np.isfinite(errors)]
    return ReplayResult(
        csv_path=csv_path,
        plot_path=plot_path,
        n_frames=len(results),
        home_id=home_id,
        mean_error_deg=float(np.rad2deg(finite.mean())) if len(finite) else np.nan,
        median_error_deg=float(np.rad2deg(np.median(finite))) if len(finite) else np.nan,
        mean_seconds=float(np.mean([r.seconds for _, r, _, _ in results])),
        n_no_direction=sum(not r.has_direction for i, r, _, _ in results if i != h),
    )


def _deg(value) -> str:
    return csv_cell(np.rad2deg(value), ".3f")


def _num(value) -> str:
    return csv_cell(value, ".9g")


def _replay_row(ds, i: int, r: HomeDirection, truth: float, err: float) -> list:
    return [
        ds.ids[i],
        _num(ds.t[i]),
        _num(ds.x[i]),
        _num(ds.y[i]),
        _num(ds.heading_deg[i]),
        _deg(r.bearing_world_rad),
        _deg(r.bearing_robot_rad),
        csv_cell(r.alv_length, ".6f"),
        r.align,
        _num(r.confidence),
        _deg(r.delta_rad),
        r.n_features,
        r.n_matches,
        r.n_inliers,
        _deg(truth),
        _deg(err),
    ]


def _write_csv(path: Path, rows: list) -> None:
    degrees = ("heading", "bearing_world", "bearing_robot", "delta", "true_bearing", "error")
    header = [c + ("_deg" if c in degrees else "") for c in REPLAY_COLUMNS]
    atomic_write_text(path, csv_text(header, rows))  # an unknown value is an empty cell


def _plot_replay(path: Path, ds, h: int, results) -> Path:
    """Trajectory with homing arrows (world frame) and, with positions, the angular error."""
    from alvimg.report import error_colorbar, error_colours, mark_home
    from alvimg.utils import pyplot

    plt = pyplot()
    cmap, norm = error_colours()  # the evaluate report's colours: one scale for errors

    idx = np.array([i for i, *_ in results])
    bearing = np.array([r.bearing_world_rad for _, r, _, _ in results])
    err = np.rad2deg(np.array([e for *_, e in results], dtype=float))
    xy = ds.positions_xy
    # The home frame's own "direction" is noise around a zero vector: no arrow there.
    has_xy = np.isfinite(xy[idx]).all(axis=1) & np.isfinite(bearing) & (idx != h)
    if has_xy.any() or np.isfinite(err).any():
        fig, (ax, ax_err) = plt.subplots(
            1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1.2, 1]}
        )
    else:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        ax_err = None
    if has_xy.any():
        p = xy[idx]
        ax.plot(p[:, 0], p[:, 1], "-", color="0.7", lw=1, zorder=1, label="trajectory")
        span = np.ptp(p[has_xy], axis=0).max() if has_xy.sum() > 1 else 1.0
        arrow = xy_from_compass(bearing[has_xy]) * 0.1 * max(span, 1e-6)
        q = ax.quiver(
            p[has_xy, 0],
            p[has_xy, 1],
            arrow[:, 0],
            arrow[:, 1],
            np.ma.masked_invalid(err[has_xy]),  # no error known: grey, not "no error"
            cmap=cmap.with_extremes(bad="0.6"),
            norm=norm,
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.004,
            zorder=2,
        )
        error_colorbar(fig, q, ax=ax, shrink=0.8)
        if np.isfinite(xy[h]).all():
            mark_home(ax, xy[h], label=f"home {ds.ids[h]}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8)
        ax.set_title("homing direction along the log (world frame)")
    else:
        # Markers only: bearings wrap at 360, a line between them would mislead.
        ax.plot(idx, np.rad2deg([r.bearing_robot_rad for _, r, _, _ in results]), "o")
        ax.set_ylim(0, 360)
        ax.set_yticks(range(0, 361, 90))
        ax.set_xlabel("frame")
        ax.set_ylabel("homing bearing, robot frame (deg)")
        ax.set_title("no positions in the log: robot-frame bearing per frame")
    if ax_err is not None and np.isfinite(err).any():
        t = ds.t[idx]
        x = t - np.nanmin(t) if np.isfinite(t).all() else idx
        ax_err.plot(x, err, ".-", lw=1)
        ax_err.set_ylim(0, 180)
        ax_err.set_xlabel("time since start (s)" if np.isfinite(t).all() else "frame")
        ax_err.set_ylabel("angular error (deg)")
        ax_err.axhline(90, color="0.6", ls="--", lw=0.8)
        ax_err.set_title(f"mean {np.nanmean(err):.1f}°, median {np.nanmedian(err):.1f}°")
    elif ax_err is not None:
        ax_err.text(
            0.5,
            0.5,
            "no positions: no angular error",
            ha="center",
            va="center",
            transform=ax_err.transAxes,
        )
        ax_err.set_axis_off()
    fig.suptitle(f"{ds.name}: replay to home {ds.ids[h]}")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path
