"""Benchmark ``alvimg evaluate`` against a bare SIFT loop over the same images, in one run.

Usage::

    python tools/bench_evaluate.py [DATASET] [--align MODE] [--workers N] [--repeat N]
        [-- EXTRA EVALUATE OPTIONS]

Prints, all measured now on this machine:

- the baseline: a plain single-process loop of ``cv2.SIFT_create().detectAndCompute`` over
  the dataset's images (reading included; OpenCV's default threading);
- a cold ``alvimg evaluate`` (empty cache, every capture a home, figures included, evaluate's
  default alignment unless ``--align`` names another) as a separate process, its per-stage
  times and its ratio to the baseline;
- a warm rerun with the cache (what a user waits for after changing nothing).

Timings depend on whatever else the machine runs; compare the ratios, not the seconds. CPU
seconds (every thread and worker process summed) are printed next to wall times: they move
less when other jobs share the cores, and each line ends with the 1-minute load average
before it ran (``os.getloadavg``) and the cores the hypervisor took during it on average
(``steal``, from the kernel's counters: a virtual machine's cores can be given to someone else,
which slows the two-process cold run more than the baseline). ``--repeat N`` runs the whole
comparison N times.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# This checkout's alvimg, as the evaluate runs below use (``python -m alvimg`` from here).
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def bare_sift_loop(dataset_root: Path) -> tuple[float, float, int]:
    """Wall and CPU seconds of a plain detectAndCompute loop, and the keypoint count."""
    import cv2

    from alvimg.dataset import load_dataset

    ds = load_dataset(dataset_root)
    sift = cv2.SIFT_create()
    t, cpu = time.perf_counter(), time.process_time()
    n_kp = 0
    for i in range(len(ds)):
        grey = cv2.imread(str(ds.image_path(i)), cv2.IMREAD_GRAYSCALE)
        keypoints, _ = sift.detectAndCompute(grey, None)
        n_kp += len(keypoints)
    return time.perf_counter() - t, time.process_time() - cpu, n_kp


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_cli(args: list[str]) -> tuple[float, float, str]:
    """Wall and CPU seconds (the CLI and its worker processes) of one evaluate run."""
    t, cpu = time.perf_counter(), _children_cpu()
    proc = subprocess.run(
        [sys.executable, "-m", "alvimg", "--quiet", "evaluate", *args],
        capture_output=True,
        text=True,
        env={
            **os.environ,
            "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        },
    )
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"evaluate failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return wall, _children_cpu() - cpu, proc.stdout


def load() -> str:
    """The 1-minute load average, as printed after each measurement."""
    return f"load {os.getloadavg()[0]:.1f}"


def steal_s() -> float:
    """CPU seconds the hypervisor has taken from this machine so far, all cores (0 where the
    kernel does not count them)."""
    try:
        import psutil
    except ImportError:  # pragma: no cover - dask's distributed brings it
        return 0.0
    return getattr(psutil.cpu_times(), "steal", 0.0)


def stolen(since: float, wall_s: float) -> str:
    """The cores the hypervisor took on average over the last ``wall_s`` seconds."""
    return f"steal {(steal_s() - since) / wall_s:.2f} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default="datasets/office_grid")
    from alvimg.evaluate import EvaluateSettings

    ap.add_argument("--align", default=EvaluateSettings().align, help="default: evaluate's")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=1, help="run the comparison this many times")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args = ap.parse_args(argv[:cut])
    args.extra = argv[cut + 1 :]  # more options for evaluate, after --
    root = Path(args.dataset)
    if not (root / "captures.csv").is_file():
        sys.exit(f"{root}: no dataset here (make it with tools/make_office_grid.py)")

    for _ in range(args.repeat):
        summary = compare(root, args)
    print()
    print(summary.rstrip())


def compare(root: Path, args) -> str:
    before, st = load(), steal_s()
    base_s, base_cpu, n_kp = bare_sift_loop(root)
    print(
        f"baseline  bare cv2 SIFT loop, 1 process: {base_s:6.2f} s, cpu {base_cpu:6.2f} s "
        f"({n_kp} keypoints; {before}, {stolen(st, base_s)})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        # A cache of its own: the default (the user cache folder) would make the cold run warm.
        cache = Path(tmp) / "cache"
        cli_args = [str(root), "--align", args.align, "-o", str(out), "--cache", str(cache)]
        if args.workers:
            cli_args += ["--workers", str(args.workers)]
        cli_args += args.extra
        before, st = load(), steal_s()
        cold_s, cold_cpu, _ = run_cli(cli_args)
        before += f", {stolen(st, cold_s)}"
        metrics = json.loads((out / "metrics.json").read_text())
        stages = metrics["timings_s"]
        n_pairs = metrics["methods"][metrics["method"]]["n_pairs"]
        print(
            f"cold      alvimg evaluate ({n_pairs} pairs, align={args.align}): {cold_s:6.2f} s"
            f"   ratio to baseline {cold_s / base_s:5.2f}   cpu {cold_cpu:6.2f} s, ratio "
            f"{cold_cpu / base_cpu:5.2f}   ({before})"
        )
        print("          stages: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
        warm_s, warm_cpu, summary = run_cli(cli_args)
        print(
            f"warm      rerun with the cache: {warm_s:6.2f} s"
            f"   ratio to baseline {warm_s / base_s:5.2f}   cpu {warm_cpu:6.2f} s"
        )
        stages = json.loads((out / "metrics.json").read_text())["timings_s"]
        print("          stages: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
    return summary


if __name__ == "__main__":
    main()
