"""The sweep's outputs: ``results.csv`` (+ parquet), one figure per disturbance axis, ``report.md``.

Figures follow the paper's (a metric against a Table 2 parameter, categorical in the
values' order): per dataset and disturbance axis, AAE, median error, return ratio and
coverage, a colour per method and a line style per alignment. Where an axis has a Table 2
counterpart and the point-world study's ``summary.csv`` (``alvimg simulate --paper``) is
given, its success rate (mean over worlds 1-4) is drawn on the return-ratio panel at the
matching values: removed features out of the paper's 1000 per world for ``occlusion``, fake
counts for ``fake``, features per world for ``max_keypoints``, radians for the rotation, and
noise in metres at 2.5 m (``perturb.POINT_WORLD_DISTANCE_M``) for ``bearing_noise_deg``.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from alvimg.sweep.perturb import PERTURBATION_AXES, POINT_WORLD_DISTANCE_M, Perturbation
from alvimg.utils import atomic_path, atomic_write_text, logger, rows_csv_text, to_json

AXIS_COLUMNS = (
    "dataset",
    "homes_from",
    "features",
    "align",
    "method",
    "varied",
    *PERTURBATION_AXES,
)
METRIC_COLUMNS = (
    "aae_deg",
    "median_deg",
    "coverage",
    "rr",
    "ca",
    "aae90_deg",
    "frac_under_45",
    "frac_under_90",
    "n_pairs",
    "n_no_direction",
)
PANELS = (
    ("aae_deg", "AAE over answered pairs (deg)"),
    ("median_deg", "median error (deg)"),
    ("rr", "return ratio"),
    ("coverage", "coverage (answered pairs)"),
)
AXIS_LABELS = {
    "occlusion": "fraction of the current view's keypoints removed",
    "fake": "fake detections added to the current view",
    "bearing_noise_deg": "sd of the noise on current bearings (deg)",
    "compass_error_deg": "sd of the current compass error (deg)",
    "max_keypoints": "keypoint budget, strongest N in both views (0 = all)",
    "max_rotation_deg": "maximum random rotation of the current panorama (deg)",
}
# Image axis -> (point-world parameter, value in its units)
POINT_WORLD = {
    "occlusion": ("removed", lambda v: v * 1000.0),
    "fake": ("fake", float),
    "max_keypoints": ("features", lambda v: 1000.0 if v == 0 else float(v)),
    "max_rotation_deg": ("rotation", math.radians),
    "bearing_noise_deg": ("noise", lambda v: math.radians(v) * POINT_WORLD_DISTANCE_M),
}
METHOD_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
ALIGN_STYLES = ("-", "--", ":", "-.", (0, (5, 1)))


def result_rows(records: list[dict]) -> list[dict]:
    """One flat row per cell: every axis value, the metrics, seconds and the cell key."""
    rows = []
    for rec in records:
        m = rec["metrics"]
        row = {k: rec["axes"][k] for k in AXIS_COLUMNS}
        # Cell files hold NaN as null (JSON has no NaN).
        row.update({k: float("nan") if m.get(k) is None else m[k] for k in METRIC_COLUMNS})
        row["seconds"] = rec["seconds"]
        row["cpu_seconds"] = rec.get("cpu_seconds", float("nan"))
        row["key"] = rec["key"]
        rows.append(row)
    return rows


def write_parquet(rows: list[dict], path: Path) -> Path | None:
    """``results.parquet`` if pyarrow is importable; None otherwise."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    with atomic_path(path) as tmp:
        pq.write_table(pa.Table.from_pylist(rows), tmp)
    return path


def read_point_world(path: str) -> dict:
    """``parameter -> {value: mean success rate over worlds}`` from a study's summary.csv."""
    if not path or not Path(path).is_file():
        return {}
    out: dict = {}
    with open(path, encoding="utf-8") as f:
        for r in csv.DictReader(f):
            out.setdefault(r["parameter"], {}).setdefault(float(r["value"]), []).append(
                float(r["success_rate"])
            )
    return {p: {v: float(np.mean(s)) for v, s in vals.items()} for p, vals in out.items()}


def _point_world_at(point_world: dict, axis: str, values) -> list[float]:
    """The point-world success rate at each image-axis value (NaN where none matches)."""
    if axis not in POINT_WORLD or POINT_WORLD[axis][0] not in point_world:
        return [float("nan")] * len(values)
    name, convert = POINT_WORLD[axis]
    table = point_world[name]
    out = []
    for v in values:
        x = convert(v)
        near = min(table, key=lambda k: abs(k - x))
        ok = math.isclose(near, x, rel_tol=0.005, abs_tol=1e-9)
        out.append(table[near] if ok else float("nan"))
    return out


def axis_values(rows: list[dict], axis: str) -> list:
    """The values of ``axis`` in the cells that vary it, with the undisturbed value, sorted."""
    default = getattr(Perturbation(), axis)
    vals = {r[axis] for r in rows if r["varied"] in (axis, "default")} | {default}
    return sorted(vals)


def _curve(rows, axis, values, metric, **fixed) -> list[float]:
    sel = [
        r
        for r in rows
        if all(r[k] == v for k, v in fixed.items()) and r["varied"] in (axis, "default")
    ]
    by_value = {r[axis]: r[metric] for r in sel}
    return [float(by_value.get(v, float("nan"))) for v in values]


def plot_axis(rows, axis: str, dataset: str, point_world: dict, path: Path) -> Path:
    """Four panels (AAE, median, RR, coverage) against one disturbance axis."""
    from alvimg.utils import pyplot

    plt = pyplot()
    rows = [r for r in rows if r["dataset"] == dataset]
    values = axis_values(rows, axis)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    aligns = list(dict.fromkeys(r["align"] for r in rows))
    features = list(dict.fromkeys(r["features"] for r in rows))
    x = np.arange(len(values), dtype=float)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), dpi=100, sharex=True)
    for ax, (metric, label) in zip(axes.ravel(), PANELS, strict=True):
        for mi, method in enumerate(methods):
            for ai, align in enumerate(aligns):
                for feat in features:
                    y = _curve(
                        rows, axis, values, metric, method=method, align=align, features=feat
                    )
                    name = f"{method}, {align}" + (f", {feat}" if len(features) > 1 else "")
                    ax.plot(
                        x,
                        y,
                        color=METHOD_COLOURS[mi % len(METHOD_COLOURS)],
                        linestyle=ALIGN_STYLES[ai % len(ALIGN_STYLES)],
                        marker="o",
                        ms=3.5,
                        label=name,
                    )
        if metric == "rr":
            pw = _point_world_at(point_world, axis, values)
            if np.isfinite(pw).any():
                ax.plot(
                    x,
                    pw,
                    color="black",
                    linestyle="none",
                    marker="s",
                    ms=6,
                    mfc="none",
                    label="point world: success rate,\nmean of worlds 1-4 (simulate --paper)",
                )
        if metric in ("rr", "coverage"):
            ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="best")
    handles, labels = axes[1, 0].get_legend_handles_labels()
    pw_only = [(h, lab) for h, lab in zip(handles, labels, strict=True) if "point world" in lab]
    if pw_only:
        axes[1, 0].legend(*zip(*pw_only, strict=True), fontsize=7, loc="best")
    for ax in axes[1]:
        ax.set_xticks(x)
        ax.set_xticklabels([f"{v:g}" for v in values], rotation=45 if len(values) > 7 else 0)
        ax.set_xlabel(AXIS_LABELS[axis])
    fig.suptitle(f"{dataset}: homing on images against {axis}", fontsize=11)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path


def estimate_cluster(rows: list[dict], run, workers: int = 32) -> dict:
    """Wall-time estimate of the whole sweep on ``workers`` workers from measured cell costs.

    The cells' CPU seconds (each cell's share of its group's matching plus its own scoring;
    wall seconds for cells recorded without CPU time), spread evenly over the workers, plus
    10% for Dask's scheduling and transfers (``tools/bench_sweep.py`` measures that share).
    The CPU time is used because it does not grow when other work shares the cores.
    """
    cost = [r["cpu_seconds"] if math.isfinite(r["cpu_seconds"]) else r["seconds"] for r in rows]
    total = float(sum(cost))
    wall = float(sum(r["seconds"] for r in rows))
    eff = float("nan")
    if run is not None and run.computed and run.timings.get("cells_s"):
        eff = wall * run.computed / max(len(rows), 1) / (run.timings["cells_s"] * run.workers)
    return {
        "cells": len(rows),
        "cpu_seconds": total,
        "wall_seconds": wall,
        "efficiency": eff,
        "workers": workers,
        "estimate_s": 1.1 * total / workers,
    }


def _value(rows, axis, value, metric, **fixed) -> float:
    y = _curve(rows, axis, [value], metric, **fixed)
    return y[0]


def _pick(values, target):
    """The axis value nearest ``target`` (None if the axis was not run)."""
    return min(values, key=lambda v: abs(v - target)) if values else None


def claims(rows: list[dict], dataset: str) -> list[dict]:
    """The paper's claims that carry over to images, judged per method on this dataset.

    Judged with the ``truth`` alignment where the sweep has it (the paper's panoramas are
    perfectly aligned), else ``compass``; the rotation claim with the compass (which does not
    see the turn) and, as an images-only check, with the feature alignment. Each rule is
    written next to its verdict; RR is the return ratio, AAE over answered pairs.
    """
    rows = [r for r in rows if r["dataset"] == dataset]
    aligns = {r["align"] for r in rows}
    align = "truth" if "truth" in aligns else "compass" if "compass" in aligns else None
    out = []
    if align is None:
        return out
    for method in dict.fromkeys(r["method"] for r in rows):
        fx = {"method": method, "align": align}
        rr0 = _value(rows, "occlusion", 0.0, "rr", **fx)
        aae0 = _value(rows, "occlusion", 0.0, "aae_deg", **fx)

        def add(claim, found, ok, rule, method=method, rr0=rr0, used=align):
            if rr0 < 0.5 and "images only" not in claim:
                ok, rule = None, f"moot: the method fails undisturbed (RR {rr0:.2f}); " + rule
            out.append(
                {
                    "method": method,
                    "align": used,
                    "claim": claim,
                    "images": found,
                    "verdict": "-" if ok is None else "holds" if ok else "does not hold",
                    "rule": rule,
                }
            )

        occ = [v for v in axis_values(rows, "occlusion") if v > 0]
        if occ:
            v = _pick(occ, 0.5)
            rr, aae = (
                _value(rows, "occlusion", v, "rr", **fx),
                _value(rows, "occlusion", v, "aae_deg", **fx),
            )
            add(
                "removing up to 50% of the features has no significant effect (sec. 4.2)",
                f"occlusion {v:g}: RR {rr:.2f} (undisturbed {rr0:.2f}), AAE {aae:.1f} ({aae0:.1f}) deg",
                rr >= rr0 - 0.05 and aae <= aae0 + 5.0,
                "RR within 0.05 and AAE within 5 deg",
            )
            v = _pick(occ, 0.95)
            rr = _value(rows, "occlusion", v, "rr", **fx)
            add(
                "with 95% removed, success falls to 60/35/40/15% in worlds 1-4 (mean 38%)",
                f"occlusion {v:g}: RR {rr:.2f}",
                abs(rr - 0.375) <= 0.15,
                "RR within 0.15 of 0.375",
            )
        fake = [v for v in axis_values(rows, "fake") if v > 0]
        if fake:
            v = max(fake)
            rr, aae = _value(rows, "fake", v, "rr", **fx), _value(rows, "fake", v, "aae_deg", **fx)
            add(
                "adding fake features (even more than there are real ones) has no significant effect",
                f"{v:g} fakes: RR {rr:.2f} (undisturbed {rr0:.2f}), AAE {aae:.1f} ({aae0:.1f}) deg",
                rr >= rr0 - 0.05 and aae <= aae0 + 5.0,
                "RR within 0.05 and AAE within 5 deg",
            )
        noise = [v for v in axis_values(rows, "bearing_noise_deg") if v > 0]
        if noise:
            lo, hi = _pick(noise, 0.0229), _pick(noise, 11.46)
            rr_lo = _value(rows, "bearing_noise_deg", lo, "rr", **fx)
            rr_hi = _value(rows, "bearing_noise_deg", hi, "rr", **fx)
            add(
                "noise of 0.001 m is tolerated; every run fails from 0.5 m (here 0.023 and 11.5 deg)",
                f"{lo:g} deg: RR {rr_lo:.2f}; {hi:g} deg: RR {rr_hi:.2f}",
                rr_lo >= rr0 - 0.05 and rr_hi <= 0.1,
                "RR within 0.05 at the small noise, <= 0.1 at the large",
            )
        budgets = [v for v in axis_values(rows, "max_keypoints") if v > 0]
        if budgets:
            vals = sorted(budgets) + [0]
            rr = [_value(rows, "max_keypoints", v, "rr", **fx) for v in vals]
            aae = [_value(rows, "max_keypoints", v, "aae_deg", **fx) for v in vals]
            ok = all(b >= a - 0.02 for a, b in zip(rr[:-1], rr[1:], strict=True)) and all(
                b <= a + 1.0 for a, b in zip(aae[:-1], aae[1:], strict=True)
            )
            add(
                "more features give better homing (sec. 4.3)",
                "budget "
                + ", ".join(
                    f"{v or 'all'}: RR {r:.2f} / {a:.1f} deg"
                    for v, r, a in zip(vals, rr, aae, strict=True)
                ),
                ok,
                "RR never falls by more than 0.02 and AAE never rises by more than 1 deg as the budget grows",
            )
        rot = [v for v in axis_values(rows, "max_rotation_deg") if v > 0]
        if rot and "compass" in aligns:
            v = _pick(rot, 36.0)
            rr = _value(rows, "max_rotation_deg", v, "rr", method=method, align="compass")
            add(
                "homing fails when the panorama is rotated at random and not aligned (sec. 4.5)",
                f"compass alignment, rotation up to {v:g} deg: RR {rr:.2f}",
                rr <= 0.2,
                "RR <= 0.2",
                used="compass",
            )
        if rot and "features" in aligns:
            v = max(rot)
            rr = _value(rows, "max_rotation_deg", v, "rr", method=method, align="features")
            rr_f0 = _value(rows, "max_rotation_deg", 0.0, "rr", method=method, align="features")
            add(
                "(images only) aligning the views by their features undoes the rotation",
                f"features alignment, rotation up to {v:g} deg: RR {rr:.2f} (unrotated {rr_f0:.2f})",
                rr >= rr_f0 - 0.05,
                "RR within 0.05 of the unrotated",
                used="features",
            )
    return out


def _table(rows: list[dict], axis: str, dataset: str, metric: str, fmt: str) -> str:
    rows = [r for r in rows if r["dataset"] == dataset]
    values = axis_values(rows, axis)
    combos = list(dict.fromkeys((r["method"], r["align"], r["features"]) for r in rows))
    head = "| method | align | features | " + " | ".join(f"{v:g}" for v in values) + " |"
    lines = [head, "|" + "---|" * (3 + len(values))]
    for method, align, feat in combos:
        y = _curve(rows, axis, values, metric, method=method, align=align, features=feat)
        cells = ["" if not math.isfinite(v) else format(v, fmt) for v in y]
        lines.append(f"| {method} | {align} | {feat} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(spec, run, out_dir: Path, figures: bool = True) -> dict:
    """results.csv, results.parquet (if pyarrow), figures and report.md; returns their paths."""
    out_dir = Path(out_dir)
    order = (
        {m: k for k, m in enumerate(spec.methods)},
        {a: k for k, a in enumerate(spec.alignments)},
    )
    rows = sorted(
        result_rows(run.records),
        key=lambda r: (order[0].get(r["method"], 99), order[1].get(r["align"], 99)),
    )
    paths = {"csv": atomic_write_text(out_dir / "results.csv", rows_csv_text(rows))}
    parquet = write_parquet(rows, out_dir / "results.parquet")
    if parquet is not None:
        paths["parquet"] = parquet
    point_world = read_point_world(spec.point_world)
    if spec.point_world and not point_world:
        logger.warning(
            "%s: no point-world summary there; figures without the overlay", spec.point_world
        )
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    axes = [a for a in PERTURBATION_AXES if a in spec.perturbations]
    figs = []
    if figures:
        for d in datasets:
            for axis in axes:
                figs.append(
                    plot_axis(rows, axis, d, point_world, out_dir / f"sweep_{d}_{axis}.png")
                )
    paths["figures"] = figs
    est = estimate_cluster(rows, run)
    lines = [
        f"# Sweep: {Path(spec.source).name}",
        "",
        f"{len(rows)} cells ({run.computed} computed in this run, {run.skipped} from disk) on "
        f"{run.workers} worker(s) in {run.seconds:.1f} s. Datasets: {', '.join(datasets)}; "
        f"methods: {', '.join(spec.methods)}; alignments: {', '.join(spec.alignments)}; "
        f"combine: {spec.combine}; seed {spec.seed}.",
        "",
        "Every disturbance but the keypoint budget acts on the current view only; AAE and the "
        "median are over the pairs a method answered, coverage is the fraction answered, RR the "
        "return ratio of agents walking the capture grid (as `alvimg evaluate`).",
        "",
        "## Cost and a 32-worker estimate",
        "",
        f"Measured cost of all cells: {est['cpu_seconds']:.0f} CPU seconds "
        f"({est['cpu_seconds'] / max(len(rows), 1):.2f} s per cell on average: a cell's share "
        "of its group's matching plus its own scoring), "
        f"{est['wall_seconds']:.0f} s of task wall time (more when other work shares the "
        f"cores). Task time over this run's wall time x workers: {est['efficiency']:.2f}. "
        f"Estimated wall time of this sweep on a 32-worker cluster: "
        f"**{est['estimate_s']:.0f} s** (CPU seconds / 32, plus 10% for Dask).",
        "",
    ]
    for d in datasets:
        lines += [f"## {d}", ""]
        found = claims(rows, d)
        if found:
            lines += [
                "The paper's claims on images:",
                "",
                "| method | align | claim (point world) | on images | verdict | rule |",
                "|---|---|---|---|---|---|",
            ]
            lines += [
                f"| {c['method']} | {c['align']} | {c['claim']} | {c['images']} | "
                f"{c['verdict']} | {c['rule']} |"
                for c in found
            ]
            lines.append("")
        for axis in axes:
            lines += [
                f"### {axis}: {AXIS_LABELS[axis]}",
                "",
                f"![{axis}](sweep_{d}_{axis}.png)" if figures else "",
                "",
                "AAE (deg):",
                "",
                _table(rows, axis, d, "aae_deg", ".1f"),
                "",
                "Return ratio:",
                "",
                _table(rows, axis, d, "rr", ".2f"),
                "",
            ]
            pw = _point_world_at(
                point_world, axis, axis_values([r for r in rows if r["dataset"] == d], axis)
            )
            if np.isfinite(pw).any():
                lines += [
                    "Point-world success rate (mean of worlds 1-4) at the same values: "
                    + ", ".join("-" if not math.isfinite(v) else f"{v:.2f}" for v in pw),
                    "",
                ]
    lines += ["## Spec", "", "```json", to_json({"spec": spec}), "```", ""]
    paths["report"] = atomic_write_text(out_dir / "report.md", "\n".join(lines))
    return paths


__all__ = ["estimate_cluster", "plot_axis", "read_point_world", "result_rows", "write_outputs"]
