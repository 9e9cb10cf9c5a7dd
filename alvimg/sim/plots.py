"""The study's figures: success rate and iterations per parameter, and one run (Fig. 2a)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from alvimg.sim.parameters import PARAMETER_BY_NAME, value_label
from alvimg.sim.simulate import REASONS, SimSettings, simulate_run
from alvimg.utils import atomic_path


def plot_parameter(summary: list[dict], name: str, path) -> Path:
    """Success rate (top) and median iterations (bottom) against value, one line per world.

    The value axis is categorical in Table 2 order; worlds are nudged sideways so that equal
    values (often 100%) stay visible.
    """
    from alvimg.utils import pyplot

    plt = pyplot()

    rows = [r for r in summary if r["parameter"] == name]
    values = list(dict.fromkeys(r["value"] for r in rows))
    worlds = sorted({r["world"] for r in rows})
    p = PARAMETER_BY_NAME[name]
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(7.5, 6.0), dpi=150, sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    x = np.arange(len(values), dtype=float)
    for k, w in enumerate(worlds):
        cell = {r["value"]: r for r in rows if r["world"] == w}
        dx = (k - (len(worlds) - 1) / 2) * 0.06
        rate = [100 * cell[v]["success_rate"] for v in values]
        its = [cell[v]["median_iterations"] for v in values]
        marker = "osD^v"[k % 5]
        top.plot(x + dx, rate, marker=marker, ms=5, label=f"world {w}")
        bottom.plot(x + dx, its, marker=marker, ms=4)
    top.set_ylim(-5, 105)
    top.set_ylabel("successful runs (%)")
    n = rows[0]["n_runs"]
    top.set_title(f"ALV homing, {n} runs per world and value", fontsize=10)
    top.legend(loc="best", fontsize=8)
    bottom.set_yscale("log")
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    bottom.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    bottom.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    bottom.yaxis.set_minor_formatter(NullFormatter())
    bottom.set_ylabel("median iterations\n(successful runs)")
    extra = set(values) - set(p.values)  # beyond Table 2 (sec. 4.2's 100,000 fakes)
    bottom.set_xticks(x)
    bottom.set_xticklabels(
        [
            value_label(name, v) + ("*" if v in p.italic else "") + (" (4.2)" if v in extra else "")
            for v in values
        ],
        rotation=45 if len(values) > 8 else 0,
    )
    bottom.set_xlabel(p.label + (" (* second experiment)" if p.italic else ""))
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(path)


def plot_trajectory(settings: SimSettings, seed, path) -> Path:
    """One run drawn like the paper's Fig. 2a: walls' features, start, goal, the path."""
    from alvimg.utils import pyplot

    plt = pyplot()

    res, path_xy = simulate_run(settings, seed, record_path=True)
    features = settings.room().sample_features(settings.n_features, np.random.default_rng(seed))
    fig, ax = plt.subplots(figsize=(5.5, 6.0), dpi=150)
    ax.scatter(features[:, 0], features[:, 1], s=2, c="k", label="features")
    ax.plot(path_xy[:, 0], path_xy[:, 1], "-", c="g", lw=0.8)
    ax.scatter(
        path_xy[:, 0],
        path_xy[:, 1],
        s=18,
        facecolors="none",
        edgecolors="g",
        label=f"path ({res.iterations[0]} steps)",
    )
    start_xy, goal_xy = settings.start_goal_xy_m()
    ax.plot(*start_xy, "bs", ms=8, label="start")
    ax.plot(*goal_xy, "r*", ms=12, label="goal")
    # Wall letters as in the paper's Fig. 2a, just inside each present wall's midpoint.
    for wall in settings.room().walls():
        mid = np.mean([wall.start_xy, wall.end_xy], axis=0) + 0.25 * np.array(wall.normal_xy)
        ax.text(*mid, wall.name, fontsize=14, fontweight="bold", ha="center", va="center")
    ax.set_aspect("equal")
    ax.set_xlabel("x, east (m)")
    ax.set_ylabel("y, north (m)")
    outcome = "arrived" if res.success[0] else f"failed ({REASONS[res.reason[0]]})"
    ax.set_title(f"world {settings.world}, {settings.n_features} features: {outcome}")
    # Below the axes: inside, it would hide the features of a wall.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(path)
