"""How ``alvimg evaluate --max-pair-distance`` grows with the captures, at a fixed density.

Usage::

    python tools/bench_scale.py [--sizes 100,300,1000,3000] [--renders DIR] [--radius 2]
        [--all-pairs-up-to 300] [--workers 2] [-- EXTRA EVALUATE OPTIONS]

For each size M it renders (once: the renders are kept in ``--renders`` and reused; rendering
is not timed) a random layout of M office captures at 512 x 256, about one capture per square
metre of floor: rooms in a row (``--rooms``, at most 6), each sized so that the rooms together
have about 1.1 M square metres. It then runs ``alvimg evaluate --max-pair-distance R`` (cold:
an empty cache; no figures) as a separate process and prints, per size:

- wall and CPU seconds (the CLI and its worker processes);
- peak RSS: the largest sum over the process tree (sampled every 0.1 s with psutil), and the
  largest single process (``getrusage`` of a wrapper process, exact);
- the pairs scored, the headline method's AAE, and the 1-minute load average before the run
  (other jobs stretch the wall time; the CPU time moves less);

then the fitted exponent (least squares on log-log) of wall time, CPU time and peak RSS
against the captures. Where M <= ``--all-pairs-up-to`` the all-pairs run (every ordered
pair) is measured too, side by side, as the baseline.

The lead's full run (about 40 min of rendering the first time, on 2 cores)::

    nice python tools/bench_scale.py --sizes 100,300,1000,3000 --renders /work/scale_renders
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
FLOOR_PER_CAPTURE_M2 = 1.1  # floor per capture: about one capture per square metre, the
# furniture along the walls and the clearance around each camera taking the rest
ROOM_ASPECT = 7.0 / 6.0  # length (x) over depth (y), the office's default room
MAX_ROOMS = 6  # what alvimg render office allows

# Measures one command: runs it, samples the RSS of its process tree, prints a JSON line.
_MEASURE = r"""
import json, resource, subprocess, sys, time
import psutil
t0 = time.perf_counter()
proc = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
root, peak = psutil.Process(proc.pid), 0
while proc.poll() is None:
    try:
        tree = [root, *root.children(recursive=True)]
        total = 0
        for p in tree:
            try:
                total += p.memory_info().rss
            except psutil.Error:
                pass
        peak = max(peak, total)
    except psutil.Error:
        pass
    time.sleep(0.1)
out = proc.stdout.read().decode()
wall = time.perf_counter() - t0
u = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"rc": proc.returncode, "wall_s": wall, "cpu_s": u.ru_utime + u.ru_stime,
                  "max_process_rss_mb": u.ru_maxrss / 1024, "tree_rss_mb": peak / 2**20,
                  "output": out}))
"""


def layout(m: int) -> tuple[int, float, float]:
    """Rooms and room size (x, y metres) for ``m`` captures at the bench's density."""
    rooms = min(MAX_ROOMS, max(1, round(m / 33)))
    area = FLOOR_PER_CAPTURE_M2 * m / rooms
    depth = math.sqrt(area / ROOM_ASPECT)
    return rooms, round(ROOM_ASPECT * depth, 2), round(depth, 2)


def render(m: int, renders: Path, workers: int, seed: int) -> Path:
    """The random layout of ``m`` captures (rendered now unless a finished render of them is
    in ``renders``: its folder holds render.json and a captures.csv of ``m`` rows)."""
    rooms, lx, ly = layout(m)
    folder = renders / f"office_random_{m}_seed{seed}"
    captures = folder / "captures.csv"
    if (folder / "render.json").is_file() and captures.is_file():
        if len(captures.read_text().splitlines()) == m + 1:  # a finished render: reused
            print(f"# {m} captures: {rooms} room(s) of {lx} x {ly} m in {folder} (reused)")
            return folder
    args = ["--rooms", str(rooms), "--room", str(lx), str(ly), "2.7", "--layout", "random"]
    args += ["--n-random", str(m), "--min-separation", "0.5", "--width", "512"]
    args += ["--seed", str(seed), "-j", str(workers), "-o", str(folder)]
    t = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "alvimg", "--quiet", "render", "office", *args],
        env=ENV,
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        sys.exit(f"render of {m} captures failed:\n{proc.stdout}\n{proc.stderr}")
    print(
        f"# {m} captures: {rooms} room(s) of {lx} x {ly} m in {folder} "
        f"({time.perf_counter() - t:.0f} s, untimed)",
        flush=True,
    )
    return folder


def evaluate(folder: Path, options: list[str]) -> dict:
    """One cold evaluate run, measured by the wrapper; its pairs scored from metrics.json."""
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        cmd = [sys.executable, "-m", "alvimg", "--quiet", "evaluate", str(folder)]
        # Its own empty cache: the default one is the user's, shared by every run (warm).
        cmd += ["-o", f"{tmp}/out", "--cache", f"{tmp}/cache", "--no-figures", *options]
        proc = subprocess.run(
            [sys.executable, "-c", _MEASURE, *cmd], env=ENV, capture_output=True, text=True
        )
        if proc.returncode != 0:
            sys.exit(f"the measuring wrapper failed:\n{proc.stderr}")
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        if res["rc"] != 0:
            sys.exit(f"evaluate {folder} failed ({res['rc']}):\n{res['output']}")
        metrics = json.loads(Path(tmp, "out", "metrics.json").read_text())
        # pairs.csv's bytes, to compare runs' answers (the Dask run against the local pool's).
        res["pairs_csv_sha256"] = hashlib.sha256(
            Path(tmp, "out", "pairs.csv").read_bytes()
        ).hexdigest()
    first = next(iter(metrics["methods"].values()))
    res["pairs"] = first["n_pairs"]
    res["aae_deg"] = metrics["methods"][metrics["method"]]["aae_deg"]
    return res


def exponent(sizes, values) -> float:
    """Least-squares slope of log(values) against log(sizes)."""
    if len(sizes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(sizes), np.log(values), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="100,300,1000,3000", help="captures per layout")
    ap.add_argument("--renders", type=Path, default=Path("bench_scale_renders"))
    ap.add_argument("--radius", type=float, default=2.0, help="--max-pair-distance (m)")
    ap.add_argument("--all-pairs-up-to", type=int, default=300, help="baseline sizes")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--dask-at",
        type=int,
        default=1000,
        help="also run this size (if in --sizes) on a Dask LocalCluster (--scheduler local) and "
        "compare its pairs.csv with the local pool's, byte for byte (0: skip)",
    )
    ap.add_argument("extra", nargs="*", help="more evaluate options (after --)")
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
    a.renders.mkdir(parents=True, exist_ok=True)
    folders = {m: render(m, a.renders, a.workers, a.seed) for m in sizes}
    common = ["-j", str(a.workers), *a.extra]
    head = (
        f"{'captures':>8} {'run':>10} {'pairs':>8} {'wall s':>8} {'cpu s':>8} "
        f"{'tree RSS MB':>11} {'proc RSS MB':>11} {'AAE':>6} {'load':>5}"
    )
    print(head, flush=True)
    rows = {}
    for m in sizes:
        runs = [("radius", ["--max-pair-distance", str(a.radius)])]
        if m <= a.all_pairs_up_to:
            runs.append(("all pairs", []))
        if m == a.dask_at:
            runs.append(("dask", ["--max-pair-distance", str(a.radius), "--scheduler", "local"]))
        for name, opts in runs:
            load = os.getloadavg()[0]  # other jobs on the machine stretch the wall time
            r = evaluate(folders[m], [*common, *opts])
            rows[(m, name)] = r
            print(
                f"{m:>8} {name:>10} {r['pairs']:>8} {r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} "
                f"{r['tree_rss_mb']:>11.0f} {r['max_process_rss_mb']:>11.0f} "
                f"{r['aae_deg']:>5.1f}° {load:>5.1f}",
                flush=True,
            )
    if (a.dask_at, "dask") in rows:
        same = (
            rows[(a.dask_at, "dask")]["pairs_csv_sha256"]
            == rows[(a.dask_at, "radius")]["pairs_csv_sha256"]
        )
        print(
            f"Dask LocalCluster at {a.dask_at} captures: pairs.csv "
            + ("identical to the local pool's" if same else "DIFFERS from the local pool's")
        )
    fit = [m for m in sizes if (m, "radius") in rows]
    for label, key in (
        ("wall time", "wall_s"),
        ("CPU time", "cpu_s"),
        ("peak tree RSS", "tree_rss_mb"),
        ("peak process RSS", "max_process_rss_mb"),
        ("pairs", "pairs"),
    ):
        values = [rows[(m, "radius")][key] for m in fit]
        print(
            f"exponent of {label} against captures (radius {a.radius:g} m): "
            f"{exponent(fit, values):.2f}"
        )


if __name__ == "__main__":
    main()
