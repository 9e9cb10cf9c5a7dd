"""Min-warping's time per pair against its previous implementation and one SIFT extraction.

Usage::

    python tools/bench_warping.py [DATASET] [--baseline-rev REV] [--captures N]

On the first ``N`` captures of DATASET (default ``datasets/office_grid``) at the default
:class:`~alvimg.homing.warping.WarpingSettings`, with every strip made beforehand (as the
method's per-capture store holds them), it times every ordered pair on one core with the
current ``min_warp`` and with the one at git revision REV (default ``824aa7f``, the
vectorised-numpy search), checks that both give the same answers, and prints:

- seconds per pair, median over the pairs, for each implementation, and their ratio, in
  CPU time (single-threaded, so what one idle core would take) and in wall time;
- one SIFT extraction of a panorama (the cost every feature method pays per image), timed
  in the same run (the machine is shared, so compare ratios);
- the first call's cost (numba's import and the compiled kernel's load from its on-disk
  cache), kept out of the per-pair figure, and the compilation itself, measured in a fresh
  process with an empty cache.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_methods import time_sift  # noqa: E402

from alvimg.dataset import load_dataset  # noqa: E402
from alvimg.homing import warping  # noqa: E402
from alvimg.loading import read_image  # noqa: E402

# A first call in a fresh process with an empty kernel cache: numba compiles the kernel.
COLD_CALL = """
import time, numpy as np
t = time.perf_counter()
from alvimg.homing import warping
s = warping.WarpingSettings()
strip = np.random.default_rng(0).uniform(0, 255, (s.rows, s.width * 3)).astype(np.float32)
view = warping.warp_view(strip, s, 3)
warping.min_warp(view, view, s)
print(time.perf_counter() - t)
"""


def module_at(rev: str):
    """``alvimg/homing/warping.py`` as of git revision ``rev``, imported under another name."""
    text = subprocess.run(
        ["git", "show", f"{rev}:alvimg/homing/warping.py"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp()) / "warping_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("warping_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["warping_baseline"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def timed(fn, *args):
    """``fn(*args)``, its CPU seconds and its wall seconds."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn(*args)
    return out, time.process_time() - cpu, time.perf_counter() - wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", type=Path, default=ROOT / "datasets" / "office_grid")
    ap.add_argument("--baseline-rev", default="824aa7f", help="git revision of the baseline")
    ap.add_argument("--captures", type=int, default=6, help="captures (N (N - 1) pairs)")
    args = ap.parse_args()

    import cv2

    cv2.setNumThreads(1)
    ds = load_dataset(args.dataset)
    s = warping.WarpingSettings()
    images = [read_image(ds.image_path(i)) for i in range(args.captures)]
    views = [
        warping.warp_view(
            warping.panorama_strip(im, ds.projection, s, oversample=s.oversample),
            s,
            s.oversample,
        )
        for im in images
    ]
    t = time.perf_counter()
    warping.min_warp(views[0], views[1], s)
    t_first = time.perf_counter() - t
    baseline = module_at(args.baseline_rev)
    baseline.min_warp(views[0], views[1], s)  # its model tables
    pairs = [(i, j) for i in range(args.captures) for j in range(args.captures) if i != j]
    t_new, t_old, worst = [], [], 0.0
    for i, j in pairs:
        (new, *times) = timed(warping.min_warp, views[i], views[j], s)
        t_new.append(times)
        (old, *times) = timed(baseline.min_warp, views[i], views[j], s)
        t_old.append(times)
        worst = max(worst, float(np.max(np.abs(np.subtract(new, old)))))
    (_, *t_sift) = timed(time_sift, images[0], 1)
    (_, *t_sift) = timed(time_sift, images[0], 1)  # its first call built the detector
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        cold = subprocess.run(
            [sys.executable, "-c", COLD_CALL], env=env, check=True, capture_output=True, text=True
        )
    t_cold = float(cold.stdout.split()[-1])
    print(
        f"min-warping, {s.width} x {s.width} search, one core, {len(pairs)} pairs of "
        f"{args.dataset.name}, strips ready; seconds of CPU (of wall, which a shared machine "
        "inflates), medians over the pairs:"
    )
    for k, clock in enumerate(("CPU", "wall")):
        mw, base = float(np.median([t[k] for t in t_new])), float(np.median([t[k] for t in t_old]))
        print(
            f"  {clock:4}: this implementation {mw:.4f} s a pair; baseline {args.baseline_rev} "
            f"{base:.4f} s ({base / mw:.1f}x); one SIFT extraction of a "
            f"{images[0].shape[1]} x {images[0].shape[0]} panorama {t_sift[k]:.4f} s: "
            f"pair / SIFT {mw / t_sift[k]:.2f} (baseline {base / t_sift[k]:.2f})"
        )
    print(
        f"  largest difference from the baseline in (alpha, psi, cost, contrast): {worst:.3g}\n"
        f"  first call, not in the figures above: {t_first:.2f} s in this process (numba "
        f"import, kernel from its cache); {t_cold:.2f} s in a fresh process with an empty "
        f"cache (import and compilation)"
    )


if __name__ == "__main__":
    main()
