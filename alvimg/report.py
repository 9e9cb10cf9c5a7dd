"""Figures and ``report.md`` for ``alvimg evaluate``.

Figures (PNG, beside the report): the homing vector field for one home (arrows at the
captures, coloured by angular error, home marked), the AAE of every home as a map over the
floor plan, the error histogram of every method, the primary ALV method next to HiSS for
the same home, and the plain ALV next to the matched-landmark ALV. Figures are redrawn only when the numbers behind them change, so a warm rerun
stays fast.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from alvimg.utils import atomic_path, atomic_write_text, pyplot, settings_hash

ERROR_CMAP = "RdYlGn_r"  # green = small error, red = large
ERROR_MAX_DEG = 90.0  # colour scale of angular errors; larger errors saturate
REPORT_VERSION = 2  # bump when the figures or report.md change, so warm reruns redraw them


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


def _vector_field(ax, xy, home_xy, cur_xy, est_rad, err_deg, title):
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="0.7", zorder=1)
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


def preload() -> None:
    """Import matplotlib now (about a third of a second), e.g. in a thread while waiting."""
    pyplot()


def _draw_figures(figures: dict, workers: int) -> None:
    """Call ``draw(path)`` for every figure; with workers > 1, half in a forked process."""
    import multiprocessing

    jobs = list(figures.items())
    # Heaviest (two-panel) figures first, alternated between the two processes.
    jobs.sort(key=lambda job: not job[0].name.startswith("alv_"))
    mine, theirs = jobs[0::2], jobs[1::2]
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


def _save(fig, path: Path) -> str:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    return path.name


def write_report(
    out_dir, dataset, poses, home_list, home, current, results, metrics, settings, workers: int = 1
):
    """Draw the figures and write ``report.md``; returns the report's path.

    With ``workers`` > 1 a forked process draws half of the figures (drawing and PNG
    encoding dominate the report's time; the figures are independent). A rerun with the same
    metrics and field home, whose report and figures exist, redraws nothing.

    Parameters
    ----------
    out_dir : path
        Folder of ``report.md`` and its PNG figures.
    dataset : alvimg.dataset.Dataset
    poses : alvimg.truth.Poses
        The scoring truth: positions ``xy`` (N, 2) in metres (world frame) and ``ok`` (N,).
    home_list : ndarray of int, shape (K,)
        The homes evaluated.
    home, current : ndarray of int, shape (P,)
        Capture indices of each scored pair.
    results : dict
        Method name -> ``{"est", "err", "length", "used"}`` arrays of shape (P,) (estimated
        compass bearing and angular error in rad, floor length, landmarks used) and ``metrics``.
    metrics : dict
        The run's ``metrics.json`` content.
    settings : alvimg.evaluate.EvaluateSettings
        ``method`` picks the primary method, ``field_home`` the home of the vector field.
    workers : int
        Processes drawing figures (1 or 2 are used).
    """
    out_dir = Path(out_dir)
    report_path = out_dir / "report.md"
    field_home = choose_field_home(dataset, poses, home_list, settings.field_home)
    stamp_path = out_dir / ".report_stamp"
    stamp = settings_hash({"metrics": metrics, "field_home": field_home, "version": REPORT_VERSION})
    if (
        report_path.is_file()
        and stamp_path.is_file()
        and stamp_path.read_text().strip() == stamp
        and all((out_dir / name).is_file() for name in _figures_in(report_path.read_text()))
    ):
        return report_path
    plt = pyplot()
    xy = poses.xy
    primary = settings.method if settings.method in results else next(iter(results))
    sel = home == field_home
    figures: dict[str, object] = {}  # figure key -> function drawing it into out_dir/key.png

    # 1. vector field for one home
    res = results[primary]

    def vector_field(path):
        fig, ax = plt.subplots(figsize=(6.4, 5.2))
        q = _vector_field(
            ax,
            xy[poses.ok],
            xy[field_home],
            xy[current[sel]],
            res["est"][sel],
            np.rad2deg(res["err"][sel]),
            f"{primary}, align={settings.align}: homing directions to "
            f"{dataset.ids[field_home]}\nAAE {np.rad2deg(res['err'][sel]).mean():.1f}°",
        )
        fig.colorbar(q, ax=ax, label=f"angular error (deg, clipped at {ERROR_MAX_DEG:.0f})")
        _save(fig, path)
        plt.close(fig)

    figures["vector_field"] = vector_field

    # 2. AAE per home over the floor plan
    def aae_map(path):
        per_home = res["metrics"]["aae_per_home_deg"]
        vals = np.array([per_home[dataset.ids[h]] for h in home_list])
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
            f"{primary}: AAE per home position (deg), mean {res['metrics']['aae_deg']:.1f}°",
            fontsize=10,
        )
        fig.colorbar(sc, ax=ax, label="AAE over all current positions (deg)")
        _save(fig, path)
        plt.close(fig)

    if len(home_list) > 1:
        figures["aae_map"] = aae_map

    # 3. error histogram, every method
    def error_histogram(path):
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        bins = np.linspace(0, 180, 37)
        for name, r in results.items():
            ax.hist(
                np.rad2deg(r["err"]),
                bins=bins,
                histtype="step",
                lw=1.8,
                label=f"{name} (AAE {r['metrics']['aae_deg']:.1f}°)",
            )
        for x in (45, 90):
            ax.axvline(x, color="0.6", ls=":", lw=1)
        ax.set_xlabel("angular error (deg)")
        ax.set_ylabel("pairs")
        ax.set_xlim(0, 180)
        ax.set_title(f"homing errors, align={settings.align}, {len(home)} pairs", fontsize=10)
        ax.legend(fontsize=8)
        _save(fig, path)
        plt.close(fig)

    figures["error_histogram"] = error_histogram

    # 4. ALV vs HiSS, and 5. plain vs matched ALV, same home
    def side_by_side(names):
        def draw(path):
            fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.8), sharey=True)
            for ax, name in zip(axes, names, strict=True):
                r = results[name]
                q = _vector_field(
                    ax,
                    xy[poses.ok],
                    xy[field_home],
                    xy[current[sel]],
                    r["est"][sel],
                    np.rad2deg(r["err"][sel]),
                    f"{name}: home {dataset.ids[field_home]}, AAE here "
                    f"{np.rad2deg(r['err'][sel]).mean():.1f}°\noverall "
                    f"{r['metrics']['aae_deg']:.1f}°, RR "
                    f"{r['metrics'].get('rr', float('nan')):.2f}",
                )
            fig.colorbar(q, ax=axes, label="angular error (deg)", shrink=0.85)
            _save(fig, path)
            plt.close(fig)

        return draw

    alv_name = primary if primary.startswith("alv") else ("alv" if "alv" in results else None)
    panels = {"alv_vs_hiss": (alv_name, "hiss"), "alv_plain_vs_matched": ("alv", "alv_matched")}
    for key, names in panels.items():
        if all(n in results for n in names):
            figures[key] = side_by_side(names)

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
        "| method | AAE (deg) | median (deg) | < 45 deg | < 90 deg | RR | pairs |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in m_all.items():
        lines.append(
            f"| {name} | {m['aae_deg']:.2f} | {m['median_deg']:.2f} | {m['frac_under_45']:.3f} "
            f"| {m['frac_under_90']:.3f} | {m.get('rr', float('nan')):.3f} | {m['n_pairs']} |"
        )
    rr = metrics.get("return_ratio") or {}
    if rr:
        lines += [
            "",
            f"AAE: mean angular error over the current positions of a home, averaged over homes "
            f"(Vardy and Moller). RR: an agent starts at every capture, moves "
            f"{rr['step_m']:.3f} m per step along the homing direction of its nearest capture, "
            f"and succeeds within {rr['radius_m']:.3f} m of home before walking "
            f"{rr['limit_x_distance']:g} x its start distance (capture spacing "
            f"{rr['spacing_m']:.3f} m).",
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
    captions = {
        "vector_field": f"Homing vector field for home {dataset.ids[field_home]} (star): arrows "
        f"at the current positions point along the estimated homing direction, coloured by "
        f"angular error.",
        "aae_map": "AAE per home position over the floor plan.",
        "error_histogram": "Distribution of angular errors over all pairs, per method.",
        "alv_vs_hiss": "ALV and Homing in Scale Space (Churchill and Vardy) on the same home.",
        "alv_plain_vs_matched": "The paper's plain ALV over every keypoint next to the ALV over "
        "the landmarks matched between the two views, same home.",
    }
    for key, name in drawn.items():
        lines += ["", f"## {key.replace('_', ' ')}", "", f"![{key}]({name})", "", captions[key]]
    if metrics["warnings"]:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in metrics["warnings"]]
    lines += [
        "",
        "Settings, per-home numbers and timings are in `metrics.json`; every pair is "
        "in `pairs.csv`.",
        "",
    ]
    return "\n".join(lines)
