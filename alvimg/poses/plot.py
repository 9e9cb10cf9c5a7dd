"""The poses figure: recovered positions and headings over the given ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from alvimg.dataset import Dataset
from alvimg.poses.result import PosesResult
from alvimg.truth import median_spacing
from alvimg.utils import atomic_path


def plot_poses(result: PosesResult, dataset: Dataset, path: Path) -> Path:
    """Recovered positions and headings over the given ones, with their differences."""
    from alvimg.utils import pyplot

    plt = pyplot()

    reg = result.registered
    given = dataset.has_positions
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=150)
    if given.any():
        ax.scatter(
            dataset.x[given],
            dataset.y[given],
            s=60,
            facecolors="none",
            edgecolors="0.45",
            label="given position",
            zorder=2,
        )
    both = reg & given
    if both.any():
        d = result.xyz[both, :2] - dataset.positions_xy[both]
        err = np.linalg.norm(d, axis=1)
        spacing = median_spacing(dataset.positions_xy[given]) if given.sum() > 1 else 1
        # Differences are tiny next to the grid: magnify them (by 1, 2 or 5 x 10^k) so that the
        # largest is about 40% of the capture spacing.
        target = 0.4 * spacing / max(float(err.max()), 1e-12)
        gain = max(
            (m * 10.0**k for k in range(0, 7) for m in (1, 2, 5) if m * 10.0**k <= target),
            default=1.0,
        )
        ax.quiver(
            dataset.x[both],
            dataset.y[both],
            d[:, 0] * gain,
            d[:, 1] * gain,
            angles="xy",
            scale_units="xy",
            scale=1,
            color="tab:red",
            width=0.005,
            label=f"recovered - given, x{gain:g}",
            zorder=5,
        )
        rmse = float(np.sqrt(np.mean(err**2)))
        title = f"RMSE {rmse * 1000:.1f} mm, max {err.max() * 1000:.1f} mm"
    else:
        title = "no given positions"
    ax.scatter(
        result.xyz[reg, 0],
        result.xyz[reg, 1],
        s=14,
        color="tab:blue",
        label="recovered (COLMAP)",
        zorder=4,
    )
    span = np.nanmax(np.ptp(result.xyz[reg, :2], axis=0)) if reg.sum() > 1 else 1.0
    hx, hy = np.sin(result.heading_rad[reg]), np.cos(result.heading_rad[reg])
    ax.quiver(
        result.xyz[reg, 0],
        result.xyz[reg, 1],
        hx,
        hy,
        angles="xy",
        scale_units="xy",
        scale=1 / (0.05 * max(span, 1e-9)),
        color="tab:blue",
        alpha=0.45,
        width=0.003,
        label="recovered heading",
        zorder=4,
    )
    for i in np.flatnonzero(~reg & given):
        ax.annotate(dataset.ids[i], (dataset.x[i], dataset.y[i]), color="tab:orange", fontsize=7)
    if (~reg & given).any():
        ax.scatter(
            dataset.x[~reg & given],
            dataset.y[~reg & given],
            marker="x",
            color="tab:orange",
            label="not registered",
            zorder=5,
        )
    rep = result.report
    ax.set_title(
        f"{dataset.name}: {int(reg.sum())}/{len(reg)} registered "
        f"({rep.get('route', '')}, {rep.get('matching', '')}, {rep.get('mapper', '')}); {title}",
        fontsize=9,
    )
    unit = "m" if rep.get("alignment", {}).get("scale_known", True) else "spacing units"
    ax.set_xlabel(f"x east ({unit})")
    ax.set_ylabel(f"y north ({unit})")
    ax.set_aspect("equal")
    ax.margins(0.12)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path
