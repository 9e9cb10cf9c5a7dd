"""A real forward walk given "GPS": the garden walk's own track as GPS fixes and a GPS image
direction as ``heading``, scored as issue 20 scores a real street walk.

Usage::

    python tools/gps_walk.py POSES_CSV [--dataset datasets/garden_walk] [--work DIR]
        [--jitter 0,0.3,0.5,1] [--seeds 1,2,3] [--heading track|front-track|front]
        [--front-sd 30] [--declare-travel] [--methods all]

``POSES_CSV`` is ``alvimg poses DATASET``'s output (positions in units of the capture
spacing, read as metres: the walk's median step is then 1 m). Each set adds to those
positions a common offset (3 m sd per axis: a GPS's absolute error, which no bearing sees)
and a per-fix jitter of ``--jitter`` m sd per axis, and writes ``x, y`` (the fixes: also
the scoring truth, as the held-out walk's GPS track is) and ``heading``:

- ``track``: the bearing from each fix to the next (the last: from the one before), as a
  camera's GPS image direction is often computed: the direction of travel, not the
  camera's front (the garden walk's camera looks about 25 deg right of its travel);
- ``front-track``: the camera's front (from the poses) plus that bearing's error: a camera
  that faces its travel (the held-out walk's case);
- ``front``: the camera's front plus Gaussian noise of ``--front-sd`` deg.

``--declare-travel`` writes ``heading_source: travel`` in dataset.json. Every set is
scored with the default ``evaluate`` (``--align both``); the table gives each method's
median error over the pairs at least 3 m apart (an unanswered pair counts as 180 deg), the
best method's fraction of pairs answered, and the world anchor's error (the pair graph's
heading minus the camera's heading from the poses, median over captures).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FAR_M = 3.0  # the pairs: at least this far apart
BIAS_SD_M = 3.0  # the common offset of every fix (a GPS's absolute error)


def wrap_deg(a):
    return (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0


def bearings_deg(xy: np.ndarray) -> np.ndarray:
    """The bearing from each point to the next (the last: from the one before)."""
    step = np.vstack([xy[1:] - xy[:-1], xy[-1:] - xy[-2:-1]])
    return np.rad2deg(np.arctan2(step[:, 0], step[:, 1]))


def make_set(dataset, table, out: Path, jitter_m, seed, heading, front_sd, travel) -> None:
    from alvimg.dataset import TRAVEL_SOURCE, write_dataset

    rng = np.random.default_rng(seed)
    xy = table.xyz[:, :2]
    fixes = xy + rng.normal(0.0, BIAS_SD_M, 2) + rng.normal(0.0, jitter_m, xy.shape)
    front = table.heading_deg
    column = {
        "track": lambda: bearings_deg(fixes),
        "front-track": lambda: front + bearings_deg(fixes) - bearings_deg(xy),
        "front": lambda: front + rng.normal(0.0, front_sd, len(xy)),
    }[heading]()
    rows = dataset.rows()
    for row, f, h, c in zip(rows, fixes, column % 360.0, front, strict=True):
        row["x"], row["y"], row["heading"], row["camera_heading"] = f[0], f[1], h, c
    for image in dataset.images:
        target = out / image
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            os.link(dataset.root / image, target)
    source = TRAVEL_SOURCE if travel else "gps"
    write_dataset(out, rows, replace(dataset.meta, name=out.name, heading_source=source))


def score(root: Path, ev: Path) -> tuple[float, str, dict, dict]:
    """The anchor error, the column's reading, and per method the median error over the far
    pairs and the fraction answered."""
    caps = {r["id"]: r for r in csv.DictReader(open(root / "captures.csv", newline=""))}
    metrics = json.loads((ev / "metrics.json").read_text())
    health = metrics["compass_health"]
    anchor = float(
        np.median(
            [
                wrap_deg(v["heading_deg"] - float(caps[c]["camera_heading"]))
                for c, v in health["captures"].items()
            ]
        )
    )
    median, answered = {}, {}
    rows = list(csv.DictReader(open(ev / "pairs.csv", newline="")))
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        xy = np.array(
            [[float(caps[r[k]][a]) for k in ("home", "current") for a in ("x", "y")] for r in mine]
        )
        far = np.hypot(xy[:, 0] - xy[:, 2], xy[:, 1] - xy[:, 3]) >= FAR_M
        ok = np.array([r["answered"] == "1" for r in mine])
        err = np.array([float(r["error_deg"]) if r["answered"] == "1" else 180.0 for r in mine])
        median[method], answered[method] = float(np.median(err[far])), float(ok.mean())
    return anchor, health.get("reading", "compass"), median, answered


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("poses", type=Path)
    ap.add_argument("--dataset", type=Path, default=ROOT / "datasets" / "garden_walk")
    ap.add_argument("--work", type=Path, default=Path("/tmp/alvimg_gps_walk"))
    ap.add_argument("--jitter", default="0,0.3,0.5,1")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--heading", choices=("track", "front-track", "front"), default="track")
    ap.add_argument("--front-sd", type=float, default=30.0)
    ap.add_argument("--declare-travel", action="store_true")
    ap.add_argument("--methods", default="all")
    args = ap.parse_args(argv)

    from alvimg.dataset import load_dataset
    from alvimg.truth import read_poses_table

    dataset = load_dataset(args.dataset)
    table = read_poses_table(args.poses)
    if table.ids != dataset.ids:
        ap.error(f"{args.poses}: its ids are not {args.dataset}'s captures in order")
    methods = None
    for jitter in (float(v) for v in args.jitter.split(",")):
        for seed in (int(v) for v in args.seeds.split(",")):
            name = f"{args.heading}_j{jitter:g}_s{seed}" + "_travel" * args.declare_travel
            root, ev = args.work / name, args.work / f"{name}_eval"
            if not (root / "captures.csv").is_file():
                make_set(dataset, table, root, jitter, seed, args.heading, args.front_sd,
                         args.declare_travel)  # fmt: skip
            if not (ev / "metrics.json").is_file():
                subprocess.run(
                    [sys.executable, "-m", "alvimg", "evaluate", str(root), "--methods",
                     args.methods, "--no-figures", "--cache", str(args.work / "cache"),
                     "-o", str(ev)],
                    check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                    stdout=subprocess.DEVNULL,
                )  # fmt: skip
            anchor, reading, median, answered = score(root, ev)
            if methods is None:
                methods = list(median)
                print(f"{'set':24s} {'anchor':>7s} {'read':>8s} " + " ".join(
                    f"{m[:11]:>11s}" for m in methods) + "  best (answered)")  # fmt: skip
            best = min(median, key=median.get)
            print(
                f"{name:24s} {anchor:+7.1f} {reading:>8s} "
                + " ".join(f"{median[m]:11.1f}" for m in methods)
                + f"  {best} ({answered[best]:.2f})"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
