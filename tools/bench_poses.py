"""Benchmark ``alvimg poses``: the default route next to COLMAP's panorama-example route.

Runs, from a cold cache and in this one process:

* ``default``: :class:`alvimg.poses.PoseSettings()` (native EQUIRECTANGULAR camera, OpenCV
  SIFT, auto matching, global mapper);
* ``rig-exhaustive``: the route of COLMAP's ``panorama_sfm.py`` example (12 virtual pinhole
  views per panorama, rig verification, exhaustive matching, incremental mapper);
* optionally more settings (``--configs default,rig-exhaustive,incremental`` ...),

on one dataset with known truth (``x, y`` and ``heading_true`` or ``heading`` in captures.csv),
and prints wall time, stage times, registered captures and accuracy after a 2-D similarity to the
truth (position RMSE in % of the grid's extent, heading error, error of the compass bearings
between all pairs of captures), plus the time ratio against ``rig-exhaustive``.

``--grow DATASET`` also times the default route on square subsets (5x5, 7x7, 10x10 ...) of a
larger grid, to show how time grows with the number of captures.

    python tools/bench_poses.py datasets/office_grid
    python tools/bench_poses.py datasets/office_grid --grow /tmp/office10x10 --sizes 25,49,100

Long runs: the whole team shares the CPUs; run it with ``nice``.
"""

from __future__ import annotations

import argparse
import math
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from alvimg.dataset import Dataset, load_dataset
from alvimg.poses import PoseSettings, compare_to_truth, run_poses
from alvimg.utils import setup_logging

CONFIGS = {
    "default": PoseSettings(),
    # COLMAP's panorama_sfm.py example: virtual pinhole rig, COLMAP's SIFT with its defaults,
    # exhaustive matching, incremental mapper.
    "rig-exhaustive": PoseSettings(
        route="rig",
        matching="exhaustive",
        mapper="incremental",
        extractor="colmap",
        peak_threshold=0.02 / 3,
    ),
    "incremental": PoseSettings(mapper="incremental"),
    "colmap-sift": PoseSettings(extractor="colmap", peak_threshold=0.02 / 3),
    "global": PoseSettings(mapper="global"),
    "native-exhaustive": PoseSettings(matching="exhaustive"),
    "native-neighbours": PoseSettings(matching="neighbours"),
    "rig-global": PoseSettings(route="rig", matching="exhaustive", mapper="global"),
}


def truth_headings(ds: Dataset) -> np.ndarray:
    if "heading_true" in ds.extra:
        return np.radians([float(v) if v.strip() else math.nan for v in ds.extra["heading_true"]])
    return np.radians(ds.heading_deg)


def cpu_seconds() -> float:
    """CPU time of this process and all its threads (COLMAP runs in-process): unlike wall time
    it hardly changes when other jobs share the cores."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_one(ds: Dataset, settings: PoseSettings, work: Path) -> dict:
    out = work / f"out-{len(ds)}-{settings.route}-{settings.matching}-{settings.mapper}"
    shutil.rmtree(out, ignore_errors=True)  # cold: features, matches and models from scratch
    t0, c0 = time.perf_counter(), cpu_seconds()
    try:
        result = run_poses(ds, out, settings)
    except ValueError as exc:
        return {"wall_s": time.perf_counter() - t0, "error": str(exc)[:200]}
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    acc = compare_to_truth(
        result.xyz[:, :2], result.heading_rad, ds.positions_xy, truth_headings(ds)
    )
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "registered": int(result.registered.sum()),
        "n": len(ds),
        "matching": result.report["matching"],
        "pairs": result.report["pairs"],
        **{k: v for k, v in result.report["timing_s"].items() if k != "total_s"},
        **acc,
    }


def fmt(name: str, r: dict, base: dict | None) -> str:
    if "error" in r:
        return f"{name:<18} {r['wall_s']:7.1f} s  FAILED: {r['error']}"
    ratio = (
        f"{base['wall_s'] / r['wall_s']:5.2f}x {r['cpu_s']:6.1f} s {base['cpu_s'] / r['cpu_s']:5.2f}x"
        if base and "error" not in base
        else f"  -   {r['cpu_s']:6.1f} s   -  "
    )
    return (
        f"{name:<18} {r['wall_s']:7.1f} s {ratio}  {r['registered']:>3}/{r['n']:<3} "
        f"{r['matching']:<10} feat {r['features_s']:6.1f} match {r['matching_s']:6.1f} "
        f"map {r['mapping_s']:6.1f}  rmse {r['rmse'] * 1000:6.2f} mm "
        f"({r['rmse_pct_extent']:.3f}% of {r['extent']:.2f} m)  heading "
        f"{r['heading_err_deg_median']:.3f}/{r['heading_err_deg_max']:.3f} deg  bearing "
        f"{r['bearing_err_deg_median']:.3f}/{r['bearing_err_deg_max']:.3f} deg"
    )


def square_subsets(ds: Dataset, sizes: list[int]) -> list[Dataset]:
    """Square blocks of a grid dataset (its captures sorted by y then x), one per size."""
    xs, ys = np.unique(np.round(ds.x, 6)), np.unique(np.round(ds.y, 6))
    out = []
    for n in sizes:
        side = int(round(math.sqrt(n)))
        if side > min(len(xs), len(ys)):
            print(f"skipping {n}: the grid is only {len(xs)}x{len(ys)}")
            continue
        keep = np.isin(np.round(ds.x, 6), xs[:side]) & np.isin(np.round(ds.y, 6), ys[:side])
        out.append(ds.subset(np.flatnonzero(keep)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", nargs="?", default="datasets/office_grid")
    ap.add_argument(
        "--configs",
        default="default,rig-exhaustive",
        help=f"comma-separated, first is the one timed against the rest: {list(CONFIGS)}",
    )
    ap.add_argument("--grow", default=None, help="a larger grid dataset for the growth series")
    ap.add_argument("--sizes", default="25,49,100", help="subset sizes of --grow (squares)")
    ap.add_argument("--grow-configs", default="default", help="configs timed on each size")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    setup_logging(-1)
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_poses_"))
    work.mkdir(parents=True, exist_ok=True)

    ds = load_dataset(args.dataset)
    names = args.configs.split(",")
    print(f"dataset {ds.root} ({len(ds)} captures), work in {work}")
    results = {name: run_one(ds, CONFIGS[name], work / "main") for name in names}
    base = results.get("rig-exhaustive")
    print(
        "\nname                  wall  speed-up    CPU  speed-up (vs rig-exhaustive); stage wall "
        "times s; accuracy after a 2-D similarity to the truth (median/max)"
    )
    for name, r in results.items():
        print(fmt(name, r, base))

    if args.grow:
        big = load_dataset(args.grow)
        print(f"\ngrowth on subsets of {big.root} ({len(big)} captures):")
        firsts: dict[str, dict] = {}
        for sub in square_subsets(big, [int(s) for s in args.sizes.split(",")]):
            for name in args.grow_configs.split(","):
                r = run_one(sub, CONFIGS[name], work / "grow")
                first = firsts.setdefault(name, r)
                line = fmt(f"{name}@{len(sub)}", r, None)
                if "error" not in r and "error" not in first and first is not r:
                    line += (
                        f"  wall x{r['wall_s'] / first['wall_s']:.2f}, CPU "
                        f"x{r['cpu_s'] / first['cpu_s']:.2f} for x{len(sub) / first['n']:.2f} "
                        f"captures"
                    )
                print(line, flush=True)


if __name__ == "__main__":
    main()
