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
from alvimg.utils import atomic_path, atomic_write_text, degrees_text, number_text, pyplot

# Angular errors: viridis without its palest yellow (which vanishes on white), dark = small;
# colour-blind safe and light-ordered. The scale spends its colours on the answers worth
# telling apart (a square-root scale over 0-30 degrees: 0-5 deg get 40% of it); errors beyond
# it take one over-range colour, Okabe and Ito's vermillion.
ERROR_CMAP_RANGE = (0.0, 0.85)  # the part of viridis used
ERROR_MAX_DEG = 30.0  # top of the colour scale; larger errors are over-range
ERROR_OVER = "#d55e00"  # over-range colour (Okabe-Ito vermillion)
ERROR_GAMMA = 0.5  # power of the colour scale
ERROR_TICKS_DEG = (0, 2, 5, 10, 20, 30)
# One colour per method (Okabe and Ito's colour-blind-safe set, its yellow left out), with a
# line style each for print in grey.
METHOD_COLOURS = (
    "#0072b2",
    "#e69f00",
    "#009e73",
    "#cc79a7",
    "#56b4e9",
    "#d55e00",
    "#000000",
    "#999999",
)
METHOD_STYLES = ("-", "--", "-.", ":")
REPORT_VERSION = 7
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


def error_colours():
    """``(cmap, norm)`` of angular errors in degrees (see :data:`ERROR_MAX_DEG`)."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap, PowerNorm

    colours = colormaps["viridis"](np.linspace(*ERROR_CMAP_RANGE, 256))
    cmap = ListedColormap(colours).with_extremes(over=ERROR_OVER)
    return cmap, PowerNorm(ERROR_GAMMA, vmin=0.0, vmax=ERROR_MAX_DEG, clip=False)


def error_colorbar(fig, mappable, **kw):
    bar = fig.colorbar(mappable, extend="max", ticks=ERROR_TICKS_DEG, **kw)
    bar.set_label(f"angular error (°; beyond {ERROR_MAX_DEG:.0f}°: vermillion)")
    return bar


def mark_home(ax, home_xy, label: str = "home") -> None:
    """A bullseye, which no arrow resembles."""
    ax.plot(*home_xy, marker="o", ms=15, mfc="w", mec="k", mew=1.8, zorder=3, label=label)
    ax.plot(*home_xy, marker="o", ms=5, color="k", zorder=4)


def length_unit_text(poses) -> str:
    """How the report names the unit of the positions: ``m`` or ``capture spacings`` (poses
    recovered without a scale, :attr:`alvimg.truth.Poses.length_unit`)."""
    return "m" if getattr(poses, "length_unit", "m") == "m" else "capture spacings"


def _position_axes(ax, unit: str) -> None:
    ax.set_xlabel(f"x ({unit}, east)")
    ax.set_ylabel(f"y ({unit}, north)")


def _vector_field(ax, xy, home_xy, cur_xy, est_rad, err_deg, title, answered=None, unit="m"):
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="0.7", zorder=1)
    ok = np.isfinite(err_deg) if answered is None else np.asarray(answered, bool)
    if (~ok).any():  # no direction here
        ax.scatter(cur_xy[~ok, 0], cur_xy[~ok, 1], marker="x", s=22, c="k", lw=1, zorder=2)
    cur_xy, est_rad, err_deg = cur_xy[ok], est_rad[ok], err_deg[ok]
    u, v = np.sin(est_rad), np.cos(est_rad)
    cmap, norm = error_colours()
    q = ax.quiver(
        cur_xy[:, 0],
        cur_xy[:, 1],
        u,
        v,
        err_deg,
        cmap=cmap,
        norm=norm,
        angles="xy",
        scale_units="xy",
        scale=1.0 / (0.4 * _spacing(xy)),
        width=0.006,
        zorder=2,
    )
    mark_home(ax, home_xy)
    ax.set_aspect("equal")
    _position_axes(ax, unit)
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


def _nanmean_deg(err_rad) -> str:
    """Mean of the finite errors (answered pairs) as text in degrees; ``—`` if none."""
    e = np.asarray(err_rad, float)
    e = e[np.isfinite(e)]
    return degrees_text(np.rad2deg(e.mean()) if len(e) else float("nan"))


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
        f"{dataset.ids[field_home]} (bullseye)\nAAE {_nanmean_deg(res.err_rad[sel])}",
        res.answered[sel],
        unit=length_unit_text(poses),
    )
    error_colorbar(fig, q, ax=ax)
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
    vals = np.array([per_home.get(dataset.ids[h], np.nan) for h in home_list], float)
    hxy = xy[home_list]
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    top = float(np.nanmax(vals)) if np.isfinite(vals).any() else 1.0
    top = max(top, 1.0)
    sc = ax.scatter(
        hxy[:, 0],
        hxy[:, 1],
        c=vals,
        cmap="magma_r",
        marker="s",
        s=(240.0 * 35 / max(len(home_list), 35)),
        vmin=0,
        vmax=top,
        edgecolors="k",
        linewidths=0.3,
        plotnonfinite=True,
    )
    spec = ".1f" if top < 10 else ".0f"
    for (x, y), value, rgba in zip(hxy, vals, sc.to_rgba(vals), strict=True):
        ax.text(
            x,
            y,
            degrees_text(value, spec).rstrip("°"),
            ha="center",
            va="center",
            fontsize=6,
            color=readable_on(rgba),
        )
    ax.set_aspect("equal")
    pad = 0.6 * _spacing(xy)
    ax.set_xlim(np.nanmin(hxy[:, 0]) - pad, np.nanmax(hxy[:, 0]) + pad)
    ax.set_ylim(np.nanmin(hxy[:, 1]) - pad, np.nanmax(hxy[:, 1]) + pad)
    _position_axes(ax, length_unit_text(v.poses))
    ax.set_title(
        f"{primary}: AAE per home position (°), mean {degrees_text(res.metrics['aae_deg'])}",
        fontsize=10,
    )
    bar = fig.colorbar(sc, ax=ax, label="AAE over all current positions (°)")
    ticks = [t for t in bar.get_ticks() if 0 <= t < 0.93 * top]  # the maximum, not crowded
    bar.set_ticks([*ticks, top], labels=[f"{t:g}" for t in ticks] + [f"{top:{spec}} (max)"])
    _save(fig, path)
    plt.close(fig)


def readable_on(rgba) -> str:
    """Black or white: the text colour that reads on a cell of colour ``rgba`` (by its
    relative luminance, WCAG's formula; no colour at all, a NaN cell, is light grey)."""
    rgb = np.asarray(rgba, float)[:3]
    linear = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    luminance = float(linear @ [0.2126, 0.7152, 0.0722])
    # The luminance at which black and white text have equal contrast: (L + 0.05) ratios.
    return "k" if luminance > 0.179 else "w"


def _method_style(k: int) -> dict:
    return {
        "color": METHOD_COLOURS[k % len(METHOD_COLOURS)],
        "ls": METHOD_STYLES[(k // len(METHOD_COLOURS) + k) % len(METHOD_STYLES)],
    }


def _legend_below(fig, n: int) -> None:
    """The legend under the axes and their labels, off the data (a constrained layout)."""
    fig.legend(fontsize=7, loc="outside lower center", ncol=min(n, 2), frameon=False)


def _fig_error_cumulative(path, v: _View) -> None:
    plt, settings, home, results = v.plt, v.settings, v.home, v.results
    fig, ax = plt.subplots(
        figsize=(6.4, 4.0 + 0.18 * ((len(results) + 1) // 2)), layout="constrained"
    )
    for k, (name, r) in enumerate(results.items()):
        err = np.sort(np.rad2deg(r.err_rad[np.isfinite(r.err_rad)]))
        frac = np.arange(1, len(err) + 1) / max(len(r.err_rad), 1)
        m = r.metrics
        ax.step(
            np.r_[0.0, err, 180.0],
            np.r_[0.0, frac, frac[-1] if len(frac) else 0.0],
            where="post",
            lw=1.6,
            label=f"{name} (AAE {degrees_text(m['aae_deg'])}, coverage {m.get('coverage', 1):.2f})",
            **_method_style(k),
        )
    for x in (45, 90):
        ax.axvline(x, color="0.5", ls=":", lw=1)
        ax.text(x, 0.02, f" {x}°", color="0.35", fontsize=8, ha="left", va="bottom")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlim(0, 180)
    # Plain tick labels: the log axes' default 10^k labels go through mathtext (slow).
    ax.set_xticks([0, 1, 10, 100, 180], ["0", "1", "10", "100", "180"])
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("angular error (°; linear below 1°, logarithmic above)")
    ax.set_ylabel("fraction of all pairs with error ≤ x")
    ax.set_title(
        f"cumulative homing errors, align={settings.align}, {len(home)} pairs", fontsize=10
    )
    ax.grid(alpha=0.3)
    _legend_below(fig, len(results))
    _save(fig, path)
    plt.close(fig)


# AAE by distance: the y axis reaches past the largest AAE under this (degrees); a method
# above it is drawn at the top edge with its value, so that a failing method does not squash
# the others into the bottom of a linear axis.
BY_DISTANCE_SHOWN_DEG = 45.0


def _fig_aae_by_distance(path, v: _View) -> None:
    from alvimg.scoring import DISTANCE_BANDS_M, band_label

    plt, results = v.plt, v.results
    first = next(iter(results.values()))
    distance = first.distance_m
    unit = " m" if length_unit_text(v.poses) == "m" else ""  # the axis label names spacings
    bands = [(lo, hi) for lo, hi in DISTANCE_BANDS_M]
    in_band = [(distance >= lo) & (distance < hi) for lo, hi in bands]
    keep = [k for k, b in enumerate(in_band) if b.any()]
    x = np.array([distance[in_band[k]].mean() for k in keep])
    values = {
        name: np.array(
            [
                np.nan
                if (a := r.metrics["aae_by_distance_deg"][band_label(*bands[k])]) is None
                else a
                for k in keep
            ],
            float,
        )
        for name, r in results.items()
    }
    finite = np.concatenate([a[np.isfinite(a)] for a in values.values()] + [np.zeros(1)])
    under = finite[finite <= BY_DISTANCE_SHOWN_DEG]
    top = 1.15 * (under.max() if under.max() > 0 else finite.max() or 1.0)
    fig, ax = plt.subplots(
        figsize=(6.4, 4.0 + 0.18 * ((len(results) + 1) // 2)), layout="constrained"
    )
    step = 0.012 * (x.max() - x.min() if len(x) > 1 else 1.0)  # methods side by side
    for k, (name, vals) in enumerate(values.items()):
        style = _method_style(k)
        xs = x + (k - (len(values) - 1) / 2) * step
        shown = np.minimum(vals, top)
        ax.plot(xs, shown, marker="o", ms=5, lw=1.0, label=name, **style)
        for xv, val in zip(xs[vals > top], vals[vals > top], strict=True):
            ax.plot(xv, top, marker="^", ms=7, color=style["color"], clip_on=False)
            ax.annotate(
                f"{val:.0f}°",
                (xv, top),
                xytext=(0, -12),
                textcoords="offset points",
                ha="center",
                fontsize=7,
                color=style["color"],
            )
    ax.set_ylim(0, top)
    # The pair counts under the distances (a band's mean distance is its tick), off the data.
    labels = [
        f"{xv:.2f}{unit}\n{band_label(*bands[k])}{unit}\n{int(in_band[k].sum())} pairs"
        for xv, k in zip(x, keep, strict=True)
    ]
    ax.set_xticks(x, labels, fontsize=8)
    pad = 0.08 * (x.max() - x.min() if len(x) > 1 else 1.0)
    ax.set_xlim(min(0.0, x.min() - pad), x.max() + pad)
    ax.set_xlabel(
        "distance between current position and home"
        + ("" if unit else ", in capture spacings")
        + " (band's mean; band; pairs)"
    )
    ax.set_ylabel("AAE over answered pairs (°)")
    ax.set_title(
        "homing error by distance from home"
        + (f" (▲: above {top:.0f}°, value written)" if finite.max() > top else ""),
        fontsize=10,
        pad=10,
    )
    ax.grid(alpha=0.3)
    _legend_below(fig, len(results))
    _save(fig, path)
    plt.close(fig)


def _fig_vector_fields(path, v: _View) -> None:
    plt, dataset, poses, xy, sel, field_home, current, results = (
        v.plt,
        v.dataset,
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
    fig, axes = plt.subplots(
        rows, cols, figsize=(5.0 * cols, 3.6 * rows + 0.4), squeeze=False, layout="constrained"
    )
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
            f"{name}: AAE here {_nanmean_deg(r.err_rad[sel])}\noverall "
            f"{degrees_text(r.metrics['aae_deg'])}, RR {number_text(r.metrics.get('rr'), '.2f')}, "
            f"CA {number_text(r.metrics.get('ca'), '.2f')}",
            r.answered[sel],
            unit=length_unit_text(poses),
        )
    for ax in axes[:, 1:].ravel():
        ax.set_ylabel("")
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.suptitle(
        _short_ids(
            f"every method's homing directions to home {dataset.ids[field_home]} (bullseye; "
            f"x: no direction)",
            width=90,
        ),
        fontsize=11,
    )
    error_colorbar(fig, q, ax=axes, shrink=0.8)
    _save(fig, path)
    plt.close(fig)


def _body_mask_file(v: _View) -> Path | None:
    """The camera-body mask this run applied (``body_mask.png``), or None."""
    from alvimg.bodymask import BODY_MASK_PNG

    mask = Path(v.settings.features.mask) if v.settings.features.mask else None
    return mask if mask is not None and mask.name == BODY_MASK_PNG and mask.is_file() else None


def body_mask_figure(
    path, panorama: np.ndarray, keep: np.ndarray, title: str, vertical_fov_deg=(-90.0, 90.0)
) -> None:
    """One panorama with the camera-riding content found in it shaded, and the mask's outline.

    Parameters
    ----------
    path : the PNG to write.
    panorama : ndarray (H, W), uint8, a grey panorama of the dataset.
    keep : ndarray of bool (H, W), the keep-mask (False = masked).
    title : the figure's title.
    vertical_fov_deg : latitudes (deg) of the bottom and top edges (the rows' axis labels).
    """
    plt = pyplot()
    lo, hi = vertical_fov_deg
    height, width = panorama.shape
    shaded = np.dstack([panorama] * 3).astype(np.float32) / 255.0
    shaded[~keep] = 0.35 * shaded[~keep] + 0.65 * np.array([1.0, 0.3, 0.1])
    fig, ax = plt.subplots(figsize=(7.2, 3.9))
    ax.imshow(shaded, extent=(-180, 180, lo, hi), aspect="auto", interpolation="nearest")
    ax.contour(
        np.linspace(-180, 180, width),
        np.linspace(hi, lo, height),
        (~keep).astype(float),
        levels=[0.5],
        colors="orangered",
        linewidths=0.8,
    )
    ax.set_xlabel("longitude (deg, 0 = camera front)")
    ax.set_ylabel("latitude (deg)")
    ax.set_title(_short_ids(title, width=70), fontsize=10)
    _save(fig, Path(path))
    plt.close(fig)


def _fig_body_mask(path, v: _View) -> None:
    from alvimg.features import load_mask
    from alvimg.loading import read_image

    grey = read_image(v.dataset.image_path(v.field_home), v.dataset.projection, max_width=1024)
    keep = load_mask(_body_mask_file(v), grey.shape[1], grey.shape[0])
    body_mask_figure(
        path,
        grey,
        keep,
        f"camera-riding content masked ({100 * (1 - keep.mean()):.1f}% of the frame), "
        f"on {v.dataset.ids[v.field_home]}",
        v.dataset.projection.vertical_fov_deg,
    )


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
    # Not "body_mask": that name is the mask image itself (alvimg.bodymask.BODY_MASK_PNG).
    "camera_body": (_fig_body_mask, lambda v: _body_mask_file(v) is not None),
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
    primary = settings.method if settings.method in results else next(iter(results))
    view = _View(
        pyplot(),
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
        "| method | AAE (deg) | AAE90: no direction = 90 (deg) | median (deg) | coverage "
        "| < 45 deg | < 90 deg | RR | CA | pairs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in m_all.items():
        cells = [
            number_text(m["aae_deg"], ".2f"),
            number_text(m.get("aae90_deg", m["aae_deg"]), ".2f"),
            number_text(m["median_deg"], ".2f"),
            f"{m.get('coverage', 1.0):.3f}",
            *(number_text(m.get(k), ".3f") for k in ("frac_under_45", "frac_under_90", "rr", "ca")),
        ]
        lines.append(f"| {name} | {' | '.join(cells)} | {m['n_pairs']} |")
    bands = list(next(iter(m_all.values())).get("aae_by_distance_deg", {}))
    unit = "m" if metrics.get("truth", {}).get("length_unit", "m") == "m" else "spacings"
    if bands:
        lines += [
            "",
            "AAE over answered pairs by distance from home (deg):",
            "",
            "| method | " + " | ".join(f"{b} {unit}" for b in bands) + " |",
            "|---|" + "---|" * len(bands),
        ]
        for name, m in m_all.items():
            vals = [m["aae_by_distance_deg"][b] for b in bands]
            lines.append(f"| {name} | " + " | ".join(number_text(v, ".2f") for v in vals) + " |")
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
            f"{a['n_graph_guided_model']} were verified under the rotation the pair graph "
            f"chains to them, {a['n_fallback_visual']} failed and used the visual compass; median "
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
        "camera_body": "Camera-riding content masked",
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
        "camera_body": "Pixels that stayed put while the scene moved (the camera's own body, an "
        "operator, a pole), found over the dataset and masked before feature extraction "
        "(shaded; `body_mask.png`, white = kept). `--no-auto-mask` turns it off.",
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
