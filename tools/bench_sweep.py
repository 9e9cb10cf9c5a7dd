"""Benchmark: one sweep run serially, on LocalCluster(1) and on LocalCluster(2), in one run.

    python tools/bench_sweep.py [--dataset datasets/office_grid] [--rounds 2] [--stand-ins]

The spec: office_grid, methods alv / alv_matched / hiss, alignments compass / features, six
disturbance settings (undisturbed, 50% occlusion, 50 fakes, 1 deg noise, 90 deg rotation, a
100-keypoint budget): 6 groups of 6 cells, each group matching all 1190 ordered pairs.

Fair by construction:
- the same 36 cells in every run, each from a warm feature cache (extracted once beforehand
  and copied into every run's folder), so all three time ``run_cells`` (loading the dataset and
  the cached features, the scatter to the workers, the cells) and no feature extraction;
- every process starts warm: this process did the warm-up run, and each cluster's workers
  import the sweep's modules and read a panorama before the clock starts (a worker pays that
  once, not per cell; starting a cluster, a few seconds, is printed apart);
- the sweep's per-process memos are emptied before the serial run (the warm-up filled them);
- one thread per process for OpenBLAS / OpenCV, so the serial run is the cost of one core;
- a closed cluster's processes have all exited before the next run starts;
- rounds interleave serial, LocalCluster(1), LocalCluster(2), so that a change in the load of
  the (shared) machine hits all three alike; each round prints its figures with the load
  average, and the summary keeps each mode's best round.

Prints per round and best of rounds: the seconds of each; the speed-up of 2 workers over
serial (target >= 1.7 on two cores); Dask's per-cell overhead, (LocalCluster(1) - serial) /
cells over the serial cost per cell, i.e. (LocalCluster(1) - serial) / serial (target <= 5%);
the CPU seconds of each run (this process, which holds the scheduler, plus every process the
cluster started: nannies and workers), whose excess over serial is Dask's overhead, less
sensitive to other load on the cores than wall time; the part of it spent outside the cells'
tasks (total CPU less the cells' own ``cpu_seconds``, measured inside the tasks): the
scheduler, the event loops and the transfers, as a fraction of the cells' CPU, which compares
runs within one process tree and so barely moves with the load of the machine (a task's own
CPU time grows by 20-40% when the cores are oversubscribed); the measured CPU cost per cell;
and whether all runs gave the same results cell for cell. For the clusters, from Dask's task
stream: the fraction of the wall during which every worker computes (what keeps the speed-up
short of the worker count; it moves much less with the machine's load than the seconds do),
the delay before the first task and the longest idle gap of a worker. And how the machine's
cores were spent during each run: by this sweep, by other processes (the other load), stolen by
the hypervisor, idle: a 2-worker run can use at most the cores the others leave, so a speed-up
short of 2 with no idle core is the machine's load, not the sweep.
"""

from __future__ import annotations

import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"
# This checkout's alvimg (not an installed one): workers inherit sys.path.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

SPEC = """
seed = 1
methods = ["alv", "alv_matched", "hiss"]
alignments = ["compass", "features"]
[[datasets]]
path = "{dataset}"
[perturbations]
occlusion = [0.5]
fake = [50]
bearing_noise_deg = [1.0]
max_rotation_deg = [90]
max_keypoints = [100]
"""


def process_cpu() -> float:
    """CPU seconds of this process and of every process it started (nannies, workers)."""
    import psutil

    me = psutil.Process()
    total = 0.0
    for p in [me, *me.children(recursive=True)]:
        try:
            t = p.cpu_times()
        except psutil.Error:  # ended meanwhile
            continue
        total += t.user + t.system
    return total


def machine_cpu():
    """The machine's CPU seconds so far, all cores: (busy, stolen by the hypervisor)."""
    import psutil

    t = psutil.cpu_times()
    busy = t.user + t.nice + t.system + getattr(t, "irq", 0.0) + getattr(t, "softirq", 0.0)
    return busy, getattr(t, "steal", 0.0)


def settle(timeout_s: float = 15.0) -> None:
    """Wait until every process a closed cluster started has exited (a nanny or worker still
    shutting down would otherwise share the cores with the next run's clock)."""
    import psutil

    deadline = time.perf_counter() + timeout_s
    me = psutil.Process()
    while time.perf_counter() < deadline:
        alive = [p for p in me.children(recursive=True) if p.is_running()]
        if not alive:
            return
        psutil.wait_procs(alive, timeout=0.5)


def warm_worker(image: str) -> str:
    """Import what the cells use and read one panorama, in a worker, before timing."""
    import cv2  # noqa: F401

    import alvimg.homing  # noqa: F401
    import alvimg.pairs.verify  # noqa: F401
    from alvimg.loading import read_image
    from alvimg.sweep import cells

    cells.worker_setup()
    read_image(image)
    return cells.__file__


def utilisation(stream: list, t0: float, t1: float) -> dict:
    """From a Dask task stream (``get_task_stream``) of a run between wall clocks ``t0`` and
    ``t1`` (``time.time()``): the fraction of the wall during which every worker computes
    (the figure that does not move much with the machine's load: a worker that waits for
    work or data waits whatever the load), the delay before the first task, each worker's
    longest idle gap."""
    import numpy as np

    spans: dict = {}
    for task in stream:
        for s in task["startstops"]:
            if s["action"] == "compute":
                spans.setdefault(task["worker"], []).append((s["start"], s["stop"]))
    if not spans:
        return {"busy_s": 0.0, "all_busy": 0.0, "first_s": float("nan"), "gap_s": float("nan")}
    grid = np.arange(t0, t1, 0.005)
    busy = np.zeros((len(spans), len(grid)), bool)
    gaps = []
    for w, (_, intervals) in enumerate(sorted(spans.items())):
        intervals.sort()
        for a, b in intervals:
            busy[w, (grid >= a) & (grid < b)] = True
        ends = [t0] + [b for _, b in intervals]
        starts = [a for a, _ in intervals] + [t1]
        gaps.append(max(a - b for a, b in zip(starts, ends, strict=True)))
    return {
        "busy_s": sum(b - a for v in spans.values() for a, b in v),
        "all_busy": float(busy.all(axis=0).mean()),
        "first_s": min(a for v in spans.values() for a, _ in v) - t0,
        "gap_s": max(gaps),
    }


def main() -> None:
    import cv2

    from alvimg.parallel import DaskBackend, SerialBackend
    from alvimg.sweep import cells as cellwork
    from alvimg.sweep import load_spec
    from alvimg.sweep.runner import run_cells

    cv2.setNumThreads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="datasets/office_grid")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of the three runs")
    parser.add_argument(
        "--stand-ins",
        action="store_true",
        help="only LocalCluster(2) with sleeping stand-ins of the tasks (tools/sweep_stand_ins"
        ".py): Dask's scheduling of the graph, whatever the machine's load",
    )
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    try:
        spec_path = tmp / "bench.toml"
        spec_path.write_text(SPEC.format(dataset=Path(args.dataset).resolve()))
        spec = load_spec(spec_path)
        if args.stand_ins:
            return stand_ins(spec, tmp)
        warm = run_cells(spec, tmp / "warm", backend=SerialBackend())  # features, once
        n = len(warm.records)
        image = str(cellwork.prepare(spec.datasets[0].path).combined.image_path(0))
        keys = ("aae_deg", "median_deg", "rr", "ca", "coverage", "n_pairs")

        def same(a, b):
            return all(
                x["key"] == y["key"] and all(x["metrics"][k] == y["metrics"][k] for k in keys)
                for x, y in zip(a, b, strict=True)
            ) and len(a) == len(b)

        def timed(label, make):
            """(wall s of run_cells, CPU s of every process, cluster start s, records, CPU s
            inside the cells' tasks, task-stream figures (clusters) or None, cores used by
            (this sweep, other processes, the hypervisor, nobody) over the run)."""
            out = tmp / label
            shutil.copytree(tmp / "warm" / "features", out / "features")
            t = time.perf_counter()
            backend = make()
            start = time.perf_counter() - t
            use = None
            try:
                if hasattr(backend, "client"):
                    from distributed import get_task_stream

                    backend.client.run(warm_worker, image)
                    m0, c0, t0, w0 = machine_cpu(), process_cpu(), time.perf_counter(), time.time()
                    with get_task_stream(backend.client) as stream:
                        run = run_cells(spec, out, backend=backend)
                    wall, cpu = time.perf_counter() - t0, process_cpu() - c0
                    use = utilisation(stream.data, w0, w0 + wall)
                else:
                    cellwork._VIEWS.clear()
                    m0, c0, t0 = machine_cpu(), process_cpu(), time.perf_counter()
                    run = run_cells(spec, out, backend=backend)
                    wall, cpu = time.perf_counter() - t0, process_cpu() - c0
                m1 = machine_cpu()
                cores = os.cpu_count() or 1
                others = max(0.0, m1[0] - m0[0] - cpu) / wall
                stolen = (m1[1] - m0[1]) / wall
                machine = (
                    cpu / wall,
                    others,
                    stolen,
                    max(0.0, cores - cpu / wall - others - stolen),
                )
            finally:
                backend.close()
                settle()
            shutil.rmtree(out, ignore_errors=True)
            assert run.computed == n
            in_cells = sum(r["cpu_seconds"] for r in run.records)
            return wall, cpu, start, run.records, in_cells, use, machine

        modes = {
            "serial": SerialBackend,
            "LocalCluster(1)": lambda: DaskBackend("local", workers=1),
            "LocalCluster(2)": lambda: DaskBackend("local", workers=2),
        }
        groups = n // (len(spec.methods) * len(spec.alignments))
        print(f"sweep of {n} cells in {groups} groups on {args.dataset} (cores: {os.cpu_count()})")
        best = {m: (float("inf"), float("inf")) for m in modes}
        identical = True
        for r in range(args.rounds):
            got = {}
            for mode, make in modes.items():
                load = os.getloadavg()[0]
                wall, cpu, start, records, in_cells, use, machine = timed(
                    f"r{r}_{mode[-2] if '(' in mode else 's'}", make
                )
                identical &= same(records, warm.records)
                got[mode] = (wall, cpu)
                best[mode] = (min(best[mode][0], wall), min(best[mode][1], cpu))
                extra = f", cluster start {start:.1f} s" if start > 0.1 else ""
                print(
                    f"round {r + 1} {mode:16s} {wall:6.1f} s  CPU {cpu:6.1f} s, of which "
                    f"{cpu - in_cells:4.1f} s outside the cells' tasks "
                    f"({(cpu - in_cells) / in_cells:+.1%} of their CPU)  (load {load:.2f}{extra})"
                )
                print(
                    "      cores over the run: this sweep {:.2f}, other processes {:.2f}, stolen "
                    "by the hypervisor {:.2f}, idle {:.2f}".format(*machine)
                )
                if mode == "LocalCluster(2)" and machine[2] > 0.1:
                    print(
                        f"      the hypervisor took {machine[2]:.2f} of the {os.cpu_count()} "
                        f"cores during this run: at most {os.cpu_count() - machine[2]:.2f} were "
                        "left for the sweep, which bounds its speed-up"
                    )
                if use is not None:
                    print(
                        f"      task stream: all workers computing {use['all_busy']:.1%} of the "
                        f"wall; first task after {use['first_s']:.2f} s; longest idle gap of a "
                        f"worker {use['gap_s']:.2f} s"
                    )
            report(f"round {r + 1}", got, n)
        report(f"best of {args.rounds} round(s)", best, n)
        print(f"results identical cell for cell (all runs vs the warm-up run): {identical}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def stand_ins(spec, tmp: Path) -> None:
    """LocalCluster(2) running the sweep's graph with sleeping stand-ins of its tasks."""
    import sweep_stand_ins

    from alvimg.parallel import DaskBackend, SerialBackend
    from alvimg.sweep import cells as cellwork
    from alvimg.sweep.runner import extract_features_cached, file_sha, run_cells

    prep = cellwork.prepare(spec.datasets[0].path)
    shas = [file_sha(prep.combined.image_path(i)) for i in range(2 * prep.n)]
    out = tmp / "stand_ins"
    extract_features_cached(SerialBackend(), prep, shas, spec.features[0].settings, out)
    real = {name: getattr(cellwork, name) for name in sweep_stand_ins.TASKS}
    backend = DaskBackend("local", workers=2)
    try:
        backend.client.run(warm_worker, str(prep.combined.image_path(0)))
        for name in sweep_stand_ins.TASKS:  # the runner submits cellwork's functions
            setattr(cellwork, name, getattr(sweep_stand_ins, name))
        t0, w0 = time.perf_counter(), time.time()
        from distributed import get_task_stream

        with get_task_stream(backend.client) as stream:
            run_cells(spec, out, backend=backend)
        wall = time.perf_counter() - t0
    finally:
        for name, fn in real.items():
            setattr(cellwork, name, fn)
        backend.close()
    use = utilisation(stream.data, w0, w0 + wall)
    print(
        f"stand-ins on LocalCluster(2) (load {os.getloadavg()[0]:.2f}): {wall:.2f} s for "
        f"{use['busy_s']:.2f} s of task time ({use['busy_s'] / 2:.2f} s per worker: "
        f"{use['busy_s'] / 2 / wall:.1%} of the wall); both workers computing "
        f"{use['all_busy']:.1%} of the wall; first task after {use['first_s']:.2f} s; longest "
        f"idle gap of a worker {use['gap_s']:.2f} s"
    )


def report(title: str, got: dict, n: int) -> None:
    (ts, cs), (t1, c1), (t2, c2) = got.values()
    print(
        f"{title}: speed-up, 2 workers vs serial: {ts / t2:.2f} (target >= 1.7); "
        f"Dask overhead per cell (LocalCluster(1) - serial) / serial: {(t1 - ts) / ts:+.1%} "
        f"(target <= 5%); CPU per cell: serial {cs / n:.2f} s, LocalCluster(1) {c1 / n:.2f} s "
        f"({(c1 - cs) / cs:+.1%}), LocalCluster(2) {c2 / n:.2f} s ({(c2 - cs) / cs:+.1%})"
    )


if __name__ == "__main__":
    main()
