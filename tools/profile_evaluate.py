"""Single-thread CPU profile of a cold ``alvimg evaluate`` (what ``bench_evaluate`` times).

Usage::

    python tools/profile_evaluate.py [DATASET] [--align compass] [--top 40] [--no-profile]
        [--out DIR] [-- EXTRA EVALUATE OPTIONS]

Runs ``alvimg --quiet evaluate DATASET -j 1`` in this process with one OpenBLAS and one
OpenCV thread, an empty cache and figures on, under cProfile (or, with ``--no-profile``, bare:
then the printed CPU seconds are the run's own). Prints the process CPU seconds, the stage
times and the top functions by own time and by cumulative time. ``--out DIR`` keeps the
outputs (pairs.csv, metrics.json) there, to compare two checkouts' results byte for byte.
"""

from __future__ import annotations

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"  # before numpy loads OpenBLAS
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's alvimg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default="datasets/office_grid")
    ap.add_argument("--align", default="compass")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--no-profile", action="store_true", help="time without cProfile")
    ap.add_argument("--out", default=None, help="keep the outputs in this folder")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args = ap.parse_args(argv[:cut])
    extra = argv[cut + 1 :]

    import cv2

    cv2.setNumThreads(1)
    from alvimg.cli import cli

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "out"
        cache = Path(tmp) / "cache"
        cli_args = [
            "--quiet",
            "evaluate",
            args.dataset,
            "--align",
            args.align,
            "-j",
            "1",
            "-o",
            str(out),
            "--cache",
            str(cache),
            *extra,
        ]
        prof = None if args.no_profile else cProfile.Profile()
        t, cpu = time.perf_counter(), time.process_time()
        if prof is not None:
            prof.enable()
        try:
            cli.main(cli_args, standalone_mode=False)
        finally:
            if prof is not None:
                prof.disable()
        wall, cpu = time.perf_counter() - t, time.process_time() - cpu
        stages = json.loads((out / "metrics.json").read_text())["timings_s"]
    print(f"evaluate -j 1: wall {wall:.2f} s, cpu {cpu:.2f} s (load {os.getloadavg()[0]:.1f})")
    print("stages: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
    if prof is None:
        return
    for key in ("tottime", "cumulative"):
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats(key).print_stats(args.top)
        text = s.getvalue()
        print(text[text.index("   ncalls") :].rstrip())
        print()


if __name__ == "__main__":
    main()
