"""Figures and ``report.md`` for ``alvimg evaluate``.

Figures (PNG, 150 dpi, beside the report): the homing vector field for one home (arrows at
the captures, coloured by angular error, home marked, crosses where the method gave no
direction), the AAE of every home as a map over the floor plan, the cumulative distribution
of angular errors of every method, the AAE of every method by distance band, and the vector
fields of every method side by side for the same home. Figures are redrawn only when the
numbers behind them change, so a warm rerun stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.utils import atomic_path, atomic_write_text, pyplot

ERROR_CMAP = "RdYlGn_r"  # green = small error, red = large
ERROR_MAX_DEG = 90.0  # colour scale of angular errors; larger errors saturate
REPORT_VERSION = 6
FIGURE_DPI = 150  # bump when the figures or report.md change, so warm reruns redraw them


def choose_field_home(dataset, poses, home_list, requested: str | None) -> int:
    """The home to draw: requested id, the dataset's default home, or the most central one."""
    if requested is not None:
        h = dataset.index(requested)
        if h in set(home_list.tolist()):
            return h
    if dataset.meta.home is not None and dataset.meta.home in dataset.ids:
        h = dataset.index(dataset.meta.home)
        if h in set(home_list.tolist()):
            return h
    xy = poses.xy[home_list]
    centre = np.nanmean(poses.xy[np.isfinite(poses.xy[:, 0])], axis=0)
    return int(home_list[np.argmin(np.linalg.norm(xy - centre, axis=1))])


def _figures_in(markdown: str) -> list[str]:
    """The PNG files a report embeds."""
    import re

    return re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", markdown)


def _vector_field(ax, xy, home_xy, cur_xy, est_rad, err_deg, title, answered=None):
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="0.7", zorder=1)
    ok = np.isfinite(err_deg) if answered is None else np.asarray(answered, bool)
    if (~ok).any():  # no direction here
        ax.scatter(cur_xy[~ok, 0], cur_xy[~ok, 1], marker="x", s=22, c="k", lw=1, zorder=2)
    cur_xy, est_rad, err_deg = cur_xy[ok], est_rad[ok], err_deg[ok]
    u, v = np.sin(est_rad), np.cos(est_rad)
    q = ax.quiver(
        cur_xy[:, 0],
        cur_xy[:, 1],
        u,
        v,
        np.clip(err_deg, 0, ERROR_MAX_DEG),
        cmap=ERROR_CMAP,
        clim=(0, ERROR_MAX_DEG),
        angles="xy",
        scale_units="xy",
        scale=1.0 / (0.4 * _spacing(xy)),
        width=0.006,
        zorder=2,
    )
    ax.plot(*home_xy, marker="*", ms=16, color="crimson", mec="k", zorder=3, label="home")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(_short_ids(title), fontsize=10)
    pad = 0.6 * _spacing(xy)
    ax.set_xlim(np.nanmin(xy[:, 0]) - pad, np.nanmax(xy[:, 0]) + pad)
    ax.set_ylim(np.nanmin(xy[:, 1]) - pad, np.nanmax(xy[:, 1]) + pad)
    return q


def _short_ids(title: str, limit: int = 24, width: int = 46) -> str:
    """A title that stays within its axes (off the colour bar and the next panel): long words
    (capture ids) keep only their start and end, and long lines are wrapped."""
    import re
    import textwrap

    keep = (limit - 1) // 2
    title = re.sub(rf"\S{{{limit + 1},}}", lambda m: f"{m[0][:keep]}…{m[0][-keep:]}", title)
    return "\n".join(textwrap.fill(line, width) for line in title.split("\n"))


def _spacing(xy) -> float:
    from alvimg.truth import median_spacing

    ok = np.isfinite(xy).all(axis=1)
    return median_spacing(xy[ok]) if ok.sum() >= 2 else 1.0


def _nanmean_deg(err_rad) -> float:
    """Mean of the finite errors (answered pairs), degrees; NaN if none."""
    e = np.asarray(err_rad, float)
    e = e[np.isfinite(e)]
    return float(np.rad2deg(e.mean())) if len(e) else float("nan")


def preload() -> None:
    """Import matplotlib now (about a third of a second), e.g. in a thread while waiting,
    with the Agg renderer that :func:`tight_image` draws on (else loaded at the first draw,
    in the report's drawing process and in the main one)."""
    pyplot()
    import matplotlib.backends.backend_agg  # noqa: F401


def _split_by_cost(jobs, cost) -> tuple[list, list]:
    """Two lists of about equal total ``cost(job)``: the heaviest first, each to the lighter."""
    parts: tuple[list, list] = ([], [])
    totals = [0.0, 0.0]
    for job in sorted(jobs, key=cost, reverse=True):
        k = int(totals[1] < totals[0])
        parts[k].append(job)
        totals[k] += cost(job)
    return parts


# Drawing time of a figure relative to a one-panel figure (measured: the four-panel vector
# fields take about twice as long as any other figure).
DRAW_COST = {"vector_fields": 2.0}


def _draw_figures(figures: dict, workers: int) -> None:
    """Call ``draw(path)`` for every figure; with workers > 1, about half the drawing time
    (:data:`DRAW_COST`) in a forked process."""
    import multiprocessing

    jobs = list(figures.items())
    mine, theirs = _split_by_cost(jobs, lambda job: DRAW_COST.get(job[0].stem, 1.0))
    child = None
    if workers > 1 and theirs and "fork" in multiprocessing.get_all_start_methods():
        child = multiprocessing.get_context("fork").Process(target=_draw_jobs, args=(theirs,))
        child.start()
    else:
        mine = jobs
    _draw_jobs(mine)
    if child is not None:
        child.join()
        if child.exitcode != 0:  # draw here what the child could not (its error shows here)
            _draw_jobs(theirs)


def _draw_jobs(jobs) -> None:
    for path, draw in jobs:
        draw(path)


PAD_INCHES = 0.1  # white margin around the drawn content (savefig's default pad_inches)


def tight_image(fig, dpi: float = FIGURE_DPI, pad_inches: float = PAD_INCHES):
    """The figure rendered once at ``dpi`` and cut to its content plus ``pad_inches``.

    What ``savefig(bbox_inches="tight")`` shows, from one draw instead of its two (a layout
    pass to find the bounding box, then the drawing): the Agg canvas is drawn, the tight box
    is measured with the same renderer (text extents come from its cache) and the pixels are
    cropped, with savefig's size (whole pixels, truncated) and placement (to a sub-pixel
    shift of the anti-aliasing).

    Returns
    -------
    rgba : ndarray of shape (H, W, 4), uint8, or None where the content reaches past the
        canvas (savefig enlarges the canvas there; a crop would cut the content off).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig.set_dpi(dpi)
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    box = fig.get_tightbbox(canvas.get_renderer())  # inches, origin bottom left
    full = np.asarray(canvas.buffer_rgba())
    h, w = full.shape[:2]
    if box.x0 < 0 or box.y0 < 0 or box.x1 * dpi > w or box.y1 * dpi > h:
        return None
    box = box.padded(pad_inches)
    # savefig's sizes: the canvas truncated to whole pixels, the box's corner at its origin.
    width, height = int(box.width * dpi), int(box.height * dpi)
    x0, top = round(box.x0 * dpi), round(h - height - box.y0 * dpi)
    out = np.empty((height, width, 4), np.uint8)
    out[:] = np.round(np.array(fig.get_facecolor()) * 255).astype(np.uint8)  # the pad
    sx0, sx1 = max(x0, 0), min(x0 + width, w)
    sy0, sy1 = max(top, 0), min(top + height, h)
    out[sy0 - top : sy1 - top, sx0 - x0 : sx1 - x0] = full[sy0:sy1, sx0:sx1]
    return out


def _save(fig, path: Path) -> str:
    from PIL import Image

    rgba = tight_image(fig)
    with atomic_path(path) as tmp:
        # zlib level 1: PNG encoding about 30% faster (measured), files about 8% larger.
        if rgba is None:
            fig.savefig(tmp, dpi=FIGURE_DPI, bbox_inches="tight", pil_kwargs={"compress_level": 1})
        else:
            Image.fromarray(rgba, "RGBA").save(
                tmp, format="png", compress_level=1, dpi=(FIGURE_DPI, FIGURE_DPI)
            )
    return path.name


@dataclass(frozen=True)
class ReportData:
    """Everything the report shows, from one ``run_evaluate``."""

    dataset: object  # alvimg.dataset.Dataset
    poses: object  # alvimg.truth.Poses: positions ``xy`` (N, 2) in metres, ``ok`` (N,)
    home_list: np.ndarray  # (K,) capture indices of the homes evaluated
    home: np.ndarray  # (P,) home capture of each scored pair
    current: np.ndarray  # (P,) current capture of each scored pair
    methods: dict  # method name -> alvimg.scoring.MethodScores
    metrics: dict  # the run's metrics.json content
    settings: object  # alvimg.evaluate.EvaluateSettings: method, align, field_home


@dataclass(frozen=True)
class _View:
    """What the figure functions draw from: one report's data and choices."""

    plt: object  # matplotlib.pyplot
    ticker: object  # matplotlib.ticker
    dataset: object
    poses: object
    settings: object
    xy: np.ndarray  # (N, 2) capture positions (m)
    sel: np.ndarray  # (P,) bool: the pairs of the field home
    field_home: int  # the home the vector fields show
    current: np.ndarray  # (P,) current capture of each pair
    home: np.ndarray  # (P,) home capture of each pair
    home_list: np.ndarray  # (K,) the homes
    results: dict  # method -> MethodScores
    res: object  # the headline method's MethodScores
    primary: str  # the headline method


def _fig_vector_field(path, v: _View) -> None:
    plt, dataset, poses, settings, xy, sel, field_home, current, res, primary = (
        v.plt,
        v.dataset,
        v.poses,
        v.settings,
        v.xy,
        v.sel,
        v.field_home,
        v.current,
        v.res,
        v.primary,
    )
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    q = _vector_field(
        ax,
        xy[poses.ok],
        xy[field_home],
        xy[current[sel]],
        res.est_rad[sel],
        np.rad2deg(res.err_rad[sel]),
        f"{primary}, align={settings.align}: homing directions to "
        f"{dataset.ids[field_home]}\nAAE {_nanmean_deg(res.err_rad[sel]):.1f}°",
        res.answered[sel],
    )
    fig.colorbar(q, ax=ax, label=f"angular error (deg, clipped at {ERROR_MAX_DEG:.0f})")
    _save(fig, path)
    plt.close(fig)


def _fig_aae_map(path, v: _View) -> None:
    plt, dataset, xy, home_list, res, primary = (
        v.plt,
        v.dataset,
        v.xy,
        v.home_list,
        v.res,
        v.primary,
    )
    per_home = res.metrics["aae_per_home_deg"]
    vals = np.array([per_home.get(dataset.ids[h], np.nan) for h in home_list])
    hxy = xy[home_list]
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    sc = ax.scatter(
        hxy[:, 0],
        hxy[:, 1],
        c=vals,
        cmap="magma_r",
        marker="s",
        s=(240.0 * 35 / max(len(home_list), 35)),
        vmin=0,
        vmax=max(float(np.nanmax(vals)), 1.0),
        edgecolors="k",
        linewidths=0.3,
    )
    fmt = "{:.1f}" if np.nanmax(vals) < 10 else "{:.0f}"
    for (x, y), v in zip(hxy, vals, strict=True):
        ax.text(
            x,
            y,
            fmt.format(v),
            ha="center",
            va="center",
            fontsize=6,
            color="w" if v > 0.6 * np.nanmax(vals) else "k",
        )
    ax.set_aspect("equal")
    pad = 0.6 * _spacing(xy)
    ax.set_xlim(np.nanmin(hxy[:, 0]) - pad, np.nanmax(hxy[:, 0]) + pad)
    ax.set_ylim(np.nanmin(hxy[:, 1]) - pad, np.nanmax(hxy[:, 1]) + pad)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(
        f"{primary}: AAE per home position (deg), mean {res.metrics['aae_deg']:.1f}°",
        fontsize=10,
    )
    fig.colorbar(sc, ax=ax, label="AAE over all current positions (deg)")
    _save(fig, path)
    plt.close(fig)


def _fig_error_cumulative(path, v: _View) -> None:
    plt, settings, home, results = v.plt, v.settings, v.home, v.results
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, r in results.items():
        err = np.sort(np.rad2deg(r.err_rad[np.isfinite(r.err_rad)]))
        frac = np.arange(1, len(err) + 1) / max(len(r.err_rad), 1)
        m = r.metrics
        ax.step(
            np.r_[0.0, err, 180.0],
            np.r_[0.0, frac, frac[-1] if len(frac) else 0.0],
            where="post",
            lw=1.6,
            label=f"{name} (AAE {m['aae_deg']:.1f}°, coverage {m.get('coverage', 1):.2f})",
        )
    for x in (45, 90):
        ax.axvline(x, color="0.5", ls=":", lw=1)
        ax.text(x, 0.02, f" {x}°", color="0.35", fontsize=8, ha="left", va="bottom")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlim(0, 180)
    # Plain tick labels: the log axes' default 10^k labels go through mathtext (slow).
    ax.set_xticks([0, 1, 10, 100, 180], ["0", "1", "10", "100", "180"])
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("angular error (deg; linear below 1°, logarithmic above)")
    ax.set_ylabel("fraction of all pairs with error ≤ x")
    ax.set_title(
        f"cumulative homing errors, align={settings.align}, {len(home)} pairs", fontsize=10
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    _save(fig, path)
    plt.close(fig)


def _fig_aae_by_distance(path, v: _View) -> None:
    plt, ticker, results = v.plt, v.ticker, v.results
    bands = list(next(iter(results.values())).metrics["aae_by_distance_deg"])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    width = 0.8 / max(len(results), 1)
    for k, (name, r) in enumerate(results.items()):
        vals = [r.metrics["aae_by_distance_deg"][b] for b in bands]
        ax.bar(
            np.arange(len(bands)) + (k - (len(results) - 1) / 2) * width,
            vals,
            width,
            label=name,
        )
    ax.set_xticks(np.arange(len(bands)), [f"{b} m" for b in bands])
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    ax.set_xlabel("distance between current position and home")
    ax.set_ylabel("AAE over answered pairs (deg, log scale)")
    ax.set_title("homing error by distance from home", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    # Headroom above the tallest bar (log axis) so that the legend sits clear of the bars.
    tallest = [x for r in results.values() for x in r.metrics["aae_by_distance_deg"].values()]
    tallest = [x for x in tallest if x is not None and np.isfinite(x) and x > 0]
    if tallest:
        ax.set_ylim(min(tallest) * 0.5, max(tallest) * 6.0)
    ax.legend(fontsize=7, ncol=min(len(results), 4), loc="upper center")
    _save(fig, path)
    plt.close(fig)


def _fig_vector_fields(path, v: _View) -> None:
    plt, poses, xy, sel, field_home, current, results = (
        v.plt,
        v.poses,
        v.xy,
        v.sel,
        v.field_home,
        v.current,
        v.results,
    )
    names = list(results)
    # Near-square grid: 4 methods as 2 x 2 (not 3 + 1), 6 as 3 x 2, 7 as 3 x 3.
    cols = min(3, int(np.ceil(np.sqrt(len(names)))))
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.0 * cols, 4.3 * rows), squeeze=False)
    q = None
    for ax, name in zip(axes.ravel(), names, strict=False):
        r = results[name]
        q = _vector_field(
            ax,
            xy[poses.ok],
            xy[field_home],
            xy[current[sel]],
            r.est_rad[sel],
            np.rad2deg(r.err_rad[sel]),
            f"{name}: AAE here {_nanmean_deg(r.err_rad[sel]):.1f}°\noverall "
            f"{r.metrics['aae_deg']:.1f}°, RR {r.metrics.get('rr', float('nan')):.2f}, "
            f"CA {r.metrics.get('ca', float('nan')):.2f}",
            r.answered[sel],
        )
    for ax in axes[:, 1:].ravel():
        ax.set_ylabel("")
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.colorbar(q, ax=axes, label="angular error (deg)", shrink=0.8)
    _save(fig, path)
    plt.close(fig)


# Figure key -> (draw(path, view), whether this report has it); report.md keeps this order.
FIGURES = {
    "vector_field": (_fig_vector_field, lambda v: True),
    "aae_map": (_fig_aae_map, lambda v: len(v.home_list) > 1),
    "error_cumulative": (_fig_error_cumulative, lambda v: True),
    "aae_by_distance": (
        _fig_aae_by_distance,
        lambda v: "aae_by_distance_deg" in next(iter(v.results.values())).metrics,
    ),
    "vector_fields": (_fig_vector_fields, lambda v: len(v.results) > 1),
}


def write_report(out_dir, data: ReportData, workers: int = 1) -> Path:
    """Draw the figures and write ``report.md`` into ``out_dir``; returns the report's path.

    With ``workers`` > 1 a forked process draws about half of the figures (drawing and PNG
    encoding dominate the report's time; the figures are independent). A rerun with the
    same metrics and field home, whose report and figures exist, redraws nothing.
    """
    dataset, poses, settings, metrics = data.dataset, data.poses, data.settings, data.metrics
    home_list, home, current, results = data.home_list, data.home, data.current, data.methods
    out_dir = Path(out_dir)
    report_path = out_dir / "report.md"
    field_home = choose_field_home(dataset, poses, home_list, settings.field_home)
    stamp_path = out_dir / ".report_stamp"
    stamp = store.key("report", REPORT_VERSION, {"field_home": field_home}, [metrics])
    if (
        report_path.is_file()
        and stamp_path.is_file()
        and stamp_path.read_text().strip() == stamp
        and all((out_dir / name).is_file() for name in _figures_in(report_path.read_text()))
    ):
        return report_path
    from matplotlib import ticker

    primary = settings.method if settings.method in results else next(iter(results))
    view = _View(
        pyplot(),
        ticker,
        dataset,
        poses,
        settings,
        poses.xy,
        home == field_home,
        field_home,
        current,
        home,
        home_list,
        results,
        results[primary],
        primary,
    )
    # Figure key -> function drawing it into out_dir/key.png.
    figures = {
        key: partial(draw, v=view) for key, (draw, wanted) in FIGURES.items() if wanted(view)
    }
    drawn = {key: f"{key}.png" for key in figures}
    _draw_figures({out_dir / drawn[key]: draw for key, draw in figures.items()}, workers)

    atomic_write_text(report_path, _markdown(dataset, metrics, settings, field_home, drawn))
    atomic_write_text(stamp_path, stamp + "\n")
    return report_path


def _markdown(dataset, metrics, settings, field_home, drawn) -> str:
    m_all = metrics["methods"]
    lines = [
        f"# Homing evaluation: {dataset.name}",
        "",
        f"- dataset: `{dataset.root}` ({metrics['dataset']['n_used']} of "
        f"{metrics['dataset']['n_captures']} captures used), projection "
        f"{dataset.projection.kind} {list(dataset.projection.vertical_fov_deg)}",
        f"- alignment: `{settings.align}`; truth for scoring: {metrics['poses']} (positions "
        f"give the true directions; the heading is the homes' frame for visual and feature "
        f"alignment)",
        f"- homes: {len(metrics['homes'])} (every current position scored against each)",
        f"- headline method: `{settings.method}`",
        "",
        "## Every method on this dataset",
        "",
        "| method | AAE (deg) | AAE, no direction = 90 (deg) | median (deg) | coverage "
        "| < 45 deg | < 90 deg | RR | CA | pairs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in m_all.items():
        lines.append(
            f"| {name} | {m['aae_deg']:.2f} | {m.get('aae90_deg', m['aae_deg']):.2f} "
            f"| {m['median_deg']:.2f} | {m.get('coverage', 1.0):.3f} "
            f"| {m['frac_under_45']:.3f} | {m['frac_under_90']:.3f} "
            f"| {m.get('rr', float('nan')):.3f} | {m.get('ca', float('nan')):.3f} "
            f"| {m['n_pairs']} |"
        )
    bands = list(next(iter(m_all.values())).get("aae_by_distance_deg", {}))
    if bands:
        lines += [
            "",
            "AAE over answered pairs by distance from home (deg):",
            "",
            "| method | " + " | ".join(f"{b} m" for b in bands) + " |",
            "|---|" + "---|" * len(bands),
        ]
        for name, m in m_all.items():
            vals = [m["aae_by_distance_deg"][b] for b in bands]
            lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    compass = {n: m for n, m in m_all.items() if "compass_error_median_deg" in m}
    for name, m in compass.items():
        lines += [
            "",
            f"`{name}` estimates its own compass: median error "
            f"{m['compass_error_median_deg']:.2f} deg against the true headings, "
            f"{100 * m['compass_frac_within_2deg']:.0f}% of pairs within 2 deg.",
        ]
    rr = metrics.get("return_ratio") or {}
    if rr:
        lines += [
            "",
            f"AAE: mean angular error over the current positions of a home, averaged over homes "
            f"(Vardy and Moller), over the pairs a method answered; coverage: the fraction it "
            f"answered. RR: an agent starts at every capture, moves "
            f"{rr['step_m']:.3f} m per step along the homing direction of its nearest capture, "
            f"and succeeds within {rr['radius_m']:.3f} m of home before walking "
            f"{rr['limit_x_distance']:g} x its start distance (capture spacing "
            f"{rr['spacing_m']:.3f} m); where its nearest capture has no direction it stops "
            f"(a failure). CA: the fraction of starts in the connected region around home "
            f"from which every agent arrives (catchment area).",
        ]
    if "alv" in m_all and "alv_matched" in m_all:
        plain, matched = m_all["alv"]["aae_deg"], m_all["alv_matched"]["aae_deg"]
        lines += [
            "",
            f"Plain ALV over every keypoint: AAE {plain:.1f} deg; ALV over the landmarks "
            f"matched between the two views: {matched:.1f} deg. The ALV assumes the same "
            f"landmarks are averaged at both places. Raw detections are not the same set: "
            f"their density follows the image (a near, textured surface yields many more "
            f"keypoints), so the plain ALV leans towards whatever is near"
            + (", and here that bias dominates the homing signal." if plain > 2 * matched else "."),
        ]
    a = metrics["align_summary"]
    if a["mode"] == "features":
        lines += [
            "",
            f"Feature alignment: {a['n_rotation_model']} pairs fit a pure rotation, "
            f"{a['n_essential_model']} a rotation + translation (essential matrix), "
            f"{a['n_fallback_visual']} failed and used the visual compass; median "
            f"{a['median_inliers']:.0f} inliers.",
        ]
    if metrics.get("compass_health"):  # which captures' compass the pair graph says is off
        lines += ["", metrics["compass_health"]["summary"] + "."]
    titles = {
        "vector_field": "Homing directions to one home",
        "aae_map": "Error per home position",
        "error_cumulative": "Cumulative error of every method",
        "aae_by_distance": "Error by distance from home",
        "vector_fields": "Every method side by side",
    }
    captions = {
        "vector_field": f"Homing vector field for home {dataset.ids[field_home]} (star): arrows "
        f"at the current positions point along the estimated homing direction, coloured by "
        f"angular error.",
        "aae_map": "AAE per home position over the floor plan.",
        "error_cumulative": "Fraction of all pairs whose angular error is at most x, per "
        "method; pairs without a direction never count, so a curve ends at its coverage.",
        "aae_by_distance": "AAE over answered pairs in distance bands between the current "
        "position and home.",
        "vector_fields": f"Every method's homing directions to home {dataset.ids[field_home]} "
        f"(crosses: no direction).",
    }
    for key, name in drawn.items():
        lines += ["", f"## {titles[key]}", "", f"![{key}]({name})", "", captions[key]]
    if metrics["warnings"]:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in metrics["warnings"]]
    lines += [
        "",
        "Settings, per-home numbers and timings are in `metrics.json`; every pair is "
        "in `pairs.csv`.",
        "",
    ]
    return "\n".join(lines)
