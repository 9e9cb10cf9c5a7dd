"""Benchmark the simulator: the full Table 2 study against a plain one-run-at-a-time loop.

Runs every Table 2 parameter at every value in worlds 1-4, 20 runs each (no cache), with the
batched engine over ``--workers`` processes, and prints its wall time and throughput in feature
projections per second (by wall time and per CPU-second, which other load on the machine does
not skew). In the same process it runs a subset of the same runs (one run of every cell in every
world) with the plain loop (:func:`alvimg.sim.simulate.simulate_run`), checks that the batched engine
gives the same results for them, and prints the throughput ratios. Targets on the 2-core dev machine: study < 60 s (stretch 20 s), >= 10x the
plain loop's throughput.

    python tools/bench_simulate.py [--workers 2] [--with-extra]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from alvimg.parallel import default_workers
from alvimg.sim.parameters import StudySettings
from alvimg.sim.schedule import cell_runs, simulate_cells, study_cells
from alvimg.sim.simulate import BLIND, RunResults, simulate_run, simulate_runs


def projections(settings, results: RunResults) -> int:
    """Feature projections of runs: points seen per projection x projections made.

    A run projects once per step, once more when it ends blind (the failed step), and once
    for the home snapshot; each projection takes the present features plus the fakes.
    """
    total = 0
    for i, s in enumerate(settings):
        n_proj = results.iterations[i] + (results.reason[i] == BLIND)
        n_proj += 1 if s.home_view == "snapshot" else n_proj
        total += int(n_proj) * (s.n_features - s.n_removed + s.n_fake)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument(
        "--with-extra", action="store_true", help="also run the 100,000 fake features of sec. 4.2"
    )
    parser.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        default=StudySettings.dtype,
        help="projection arithmetic of the batched engine (default: the study's)",
    )
    parser.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="time the study and the plain loop this many times each, report the fastest "
        "(other load on the machine only ever slows a run down)",
    )
    args = parser.parse_args()

    study = StudySettings(extra_fake=(100_000,) if args.with_extra else (), dtype=args.dtype)
    cells = study_cells(study)
    unique = list({c.key: c for c in cells.values()}.values())
    runs = {c.key: cell_runs(study, c) for c in unique}

    repeat = max(1, args.repeat)
    study_s = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        results = simulate_cells(study, unique, cache_dir=None, workers=args.workers)
        study_s = min(study_s, time.perf_counter() - t0)
    # CPU time from one run in this process: pool workers need not be our children (the
    # foundation's pool starts them from a fork server), so their CPU time is not ours to read.
    c0, t0 = time.process_time(), time.perf_counter()
    simulate_cells(study, unique, cache_dir=None, workers=1)
    study_cpu, one_s = time.process_time() - c0, time.perf_counter() - t0
    n_runs = sum(len(r) for r in results.values())
    study_proj = sum(projections([r[0] for r in runs[k]], results[k]) for k in results)
    print(
        f"full Table 2 study: {len(cells)} parameter values ({len(unique)} distinct cells), "
        f"{n_runs} runs, {study_proj / 1e9:.3f} G feature projections"
    )
    print(
        f"  batched ({args.dtype}), {args.workers} worker(s), best of {repeat}: wall "
        f"{study_s:6.1f} s ({study_proj / study_s / 1e6:6.1f} M projections/s)"
    )
    print(
        f"  batched ({args.dtype}), in this process, once: wall {one_s:6.1f} s, CPU "
        f"{study_cpu:6.1f} s ({study_proj / study_cpu / 1e6:6.1f} M projections per CPU-second)"
    )

    # The subset: one run of every cell in every world (run index varying), i.e. the study's
    # mix of cells in miniature, simulated one run at a time with the plain loop.
    subset = [
        runs[c.key][w * study.runs + (i + w) % study.runs]
        for i, c in enumerate(unique)
        for w in range(len(study.worlds))
    ]
    settings = [r[0] for r in subset]
    seeds = [r[1] for r in subset]
    plain_s = math.inf
    c0 = time.process_time()
    for _ in range(repeat):
        t0 = time.perf_counter()
        plain = RunResults.concatenate(
            [simulate_run(s, seed) for s, seed in zip(settings, seeds, strict=True)]
        )
        plain_s = min(plain_s, time.perf_counter() - t0)
    plain_cpu = (time.process_time() - c0) / repeat
    batched = simulate_runs(settings, seeds)
    same = (
        np.array_equal(plain.iterations, batched.iterations)
        and np.array_equal(plain.success, batched.success)
        and np.allclose(plain.final_xy_m, batched.final_xy_m, rtol=1e-9, atol=1e-12)
    )
    fast = simulate_runs(settings, seeds, dtype="float32")
    agree = (
        f"float32: same success in {np.mean(fast.success == plain.success):.1%}, same "
        f"iterations in {np.mean(fast.iterations == plain.iterations):.1%} of the runs"
    )
    sub_proj = projections(settings, plain)
    plain_rate, plain_cpu_rate = sub_proj / plain_s, sub_proj / plain_cpu
    print(
        f"plain loop on a subset of {len(subset)} runs (one per cell and world), "
        f"{sub_proj / 1e6:.0f} M feature projections; batched float64 identical to it: "
        f"{same}; {agree}"
    )
    print(
        f"  plain loop, 1 process, best of {repeat}: wall {plain_s:6.1f} s ({plain_rate / 1e6:6.1f} M "
        f"projections/s), CPU {plain_cpu:6.1f} s ({plain_cpu_rate / 1e6:6.1f} M per CPU-second)"
    )
    wall_ratio = study_proj / study_s / plain_rate
    cpu_ratio = study_proj / study_cpu / plain_cpu_rate
    print(
        f"throughput ratio study / plain loop: {wall_ratio:.1f}x by wall time (target >= 10x), "
        f"{cpu_ratio:.1f}x per CPU-second"
    )
    print(
        f"study wall time {study_s:.1f} s (target < 60 s, stretch < 20 s); the plain loop "
        f"would take ~{study_proj / plain_rate:.0f} s for it"
    )


if __name__ == "__main__":
    main()
