"""Benchmark: one sweep run serially, on LocalCluster(1) and on LocalCluster(2), in one run.

    python tools/bench_sweep.py [--dataset datasets/office_grid] [--repeat 1]

The spec: office_grid, methods alv / alv_matched / hiss, alignments compass / features, six
disturbance settings (undisturbed, 50% occlusion, 50 fakes, 1 deg noise, 90 deg rotation, a
100-keypoint budget): 6 groups of 6 cells, each group matching all 1190 ordered pairs.
Features are extracted once beforehand and copied into every run's folder, and each cluster's
workers import the sweep's modules before the clock starts, so the three runs time the cells
only (starting a cluster, a few seconds, is not a per-cell cost). Every process runs single-threaded (OpenBLAS, OpenCV), so the
serial run is the cost of one core.

Prints: serial, LocalCluster(1) and LocalCluster(2) seconds for the cells; the speed-up of
2 workers over serial (target >= 1.7 on two cores); Dask's per-cell overhead, (LocalCluster(1)
- serial) / serial, as a fraction of a cell (target <= 5%); the measured cost per cell; the
CPU seconds of each run (this process, which holds the scheduler, plus the workers), whose
excess over the serial run is Dask's overhead independent of other load on the cores; and
whether all three gave the same results cell for cell.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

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


def worker_cpu(backend) -> float:
    """CPU seconds used so far by the backend's worker processes (0 for the serial one)."""
    if not hasattr(backend, "client"):
        return 0.0

    def cpu():
        import psutil

        t = psutil.Process().cpu_times()
        return t.user + t.system

    return float(sum(backend.client.run(cpu).values()))


def warm_up(backend) -> None:
    """Import the sweep's modules in every worker before timing: a worker pays that once
    (a few CPU seconds), not once per cell, and the serial run has them already."""
    if hasattr(backend, "client"):
        backend.client.run(lambda: __import__("alvimg.sweep.cells").__name__)


def main() -> None:
    import cv2

    from alvimg.sweep import load_spec
    from alvimg.sweep.runner import DaskBackend, SerialBackend, run_cells

    cv2.setNumThreads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="datasets/office_grid")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each, best kept")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    try:
        spec_path = tmp / "bench.toml"
        spec_path.write_text(SPEC.format(dataset=Path(args.dataset).resolve()))
        spec = load_spec(spec_path)
        warm = run_cells(spec, tmp / "warm", backend=SerialBackend())  # features, once
        n = len(warm.records)

        def timed(label, make):
            """Best wall seconds of the cells, and the CPU seconds that run used (this
            process, which holds the scheduler, plus every worker process)."""
            best, cpu, records = float("inf"), float("inf"), None
            for r in range(args.repeat):
                out = tmp / f"{label}{r}"
                shutil.copytree(tmp / "warm" / "features", out / "features")
                backend = make()
                try:
                    warm_up(backend)
                    w0, c0 = worker_cpu(backend), time.process_time()
                    run = run_cells(spec, out, backend=backend)
                    used = time.process_time() - c0 + worker_cpu(backend) - w0
                finally:
                    backend.close()
                assert run.computed == n
                best = min(best, run.timings["cells_s"])
                cpu = min(cpu, used)
                records = run.records
            return best, cpu, records

        t_serial, c_serial, rec_s = timed("serial", SerialBackend)
        t_one, c_one, rec_1 = timed("dask1", lambda: DaskBackend("local", workers=1))
        t_two, c_two, rec_2 = timed("dask2", lambda: DaskBackend("local", workers=2))
        keys = ("aae_deg", "median_deg", "rr", "coverage")
        same = all(
            a["key"] == b["key"] == c["key"]
            and all(a["metrics"][k] == b["metrics"][k] == c["metrics"][k] for k in keys)
            for a, b, c in zip(rec_s, rec_1, rec_2, strict=True)
        )
        groups = n // (len(spec.methods) * len(spec.alignments))
        print(f"sweep of {n} cells in {groups} groups on {args.dataset} (cores: {os.cpu_count()})")
        print(f"serial             {t_serial:7.1f} s   ({t_serial / n:.2f} s per cell)")
        print(f"LocalCluster(1)    {t_one:7.1f} s")
        print(f"LocalCluster(2)    {t_two:7.1f} s")
        print(f"speed-up, 2 workers vs serial: {t_serial / t_two:.2f} (target >= 1.7)")
        print(
            f"Dask overhead per cell, (LocalCluster(1) - serial) / serial: "
            f"{(t_one - t_serial) / t_serial:+.1%} of a cell (target <= 5%)"
        )
        print(
            f"CPU seconds: serial {c_serial:.1f}, LocalCluster(1) {c_one:.1f}, "
            f"LocalCluster(2) {c_two:.1f}; Dask's extra CPU per cell: "
            f"{(c_one - c_serial) / c_serial:+.1%} (1 worker), {(c_two - c_serial) / c_serial:+.1%} "
            f"(2 workers) of a cell (CPU time does not grow with other load on the cores)"
        )
        print(f"results identical cell for cell: {same}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
