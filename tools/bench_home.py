"""Benchmark the online homing API and log import.

1. Per-frame latency of ``HomingAgent.home_direction`` on 1024 x 512 panoramas next to the
   bare OpenCV SIFT call (``detectAndCompute`` with the same contrast threshold) on the same
   grey frames, in the same run. Target: within 1.2x.
2. Import throughput (frames/s) of a 1,000-frame bag written here (JPEG CompressedImage frames
   at 1024 x 512 and raw bgr8 frames at 256 x 128, each with Odometry), next to a bare
   rosbags read + deserialise of the same bag (the floor for any importer).

    python tools/bench_home.py                 # defaults: 8 frames x 4 rounds, 1000-frame bags
    python tools/bench_home.py --frames 200    # quicker

Latency is measured single-threaded (OpenCV and BLAS), which keeps the ratio steady on a
machine whose other cores are busy; ``--threads 2`` measures with two OpenCV threads.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: matching's BLAS calls single-threaded

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def render_frames(work: Path, width: int, n: int):
    from alvimg.dataset import load_dataset
    from alvimg.render.folder import make_test_dataset

    nx = int(np.ceil(np.sqrt(n)))
    ds = load_dataset(
        make_test_dataset(
            work / f"office_{width}", nx=nx, ny=int(np.ceil(n / nx)), width=width, spacing=0.4
        )
    )
    return [ds.image_path(i) for i in range(n)], ds


def bench_latency(work: Path, n: int, rounds: int) -> None:
    from alvimg.features import FeatureSettings, extract_features
    from alvimg.online import HomingAgent, OnlineSettings

    paths, ds = render_frames(work, 1024, n + 1)
    frames = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
    home, current = frames[0], frames[1:]
    fs = FeatureSettings()
    sift = cv2.SIFT_create(
        nfeatures=0, contrastThreshold=fs.contrast_threshold, edgeThreshold=fs.edge_threshold
    )

    def bare(img):
        return sift.detectAndCompute(img, None)

    agents = {
        align: HomingAgent(home, 0.0, ds.projection, OnlineSettings(align=align))
        for align in ("compass", "features")
    }
    calls = {  # name -> fn(grey image, heading)
        "sift": lambda img, heading: bare(img),
        "extract": lambda img, heading: extract_features(img, ds.projection, fs),
        "compass": lambda img, heading: agents["compass"].home_direction(img, heading),
        "features": lambda img, heading: agents["features"].home_direction(img),
    }
    timings: dict[str, list[float]] = {name: [] for name in calls}
    rng = np.random.default_rng(0)
    names = list(calls)
    for _ in range(rounds):
        for k, img in enumerate(current):
            heading = np.deg2rad(ds.heading_deg[k + 1])
            # Interleaved in a shuffled order, so load changes and cache effects hit all alike.
            for name in rng.permutation(names):
                t = time.perf_counter()
                calls[name](img, heading)
                timings[name].append(time.perf_counter() - t)
    n_kp = len(bare(current[0])[0])
    # (rounds, frames) arrays; "best" is each frame's fastest round (the least disturbed by
    # other processes), "paired" the median of per-call ratios to the SIFT call beside it.
    t = {name: np.array(v).reshape(rounds, len(current)) for name, v in timings.items()}
    best = {name: np.median(v.min(axis=0)) for name, v in t.items()}
    print(
        f"\n## Online homing latency, 1024 x 512, {len(current)} frames x {rounds} rounds, "
        f"cv2 threads {cv2.getNumThreads()}, {os.cpu_count()} cores "
        f"(~{n_kp} SIFT keypoints per frame)"
    )
    print(
        f"{'call':44s} {'median ms':>10s} {'best ms':>8s} {'ratio(best)':>12s} "
        f"{'ratio(paired)':>14s}"
    )
    labels = {
        "sift": "bare cv2 SIFT detectAndCompute (baseline)",
        "extract": "alvimg.features.extract_features",
        "compass": "HomingAgent.home_direction, align=compass",
        "features": "HomingAgent.home_direction, align=features",
    }
    for name, label in labels.items():
        paired = np.median(t[name] / t["sift"])
        print(
            f"{label:44s} {np.median(t[name]) * 1000:10.1f} {best[name] * 1000:8.1f} "
            f"{best[name] / best['sift']:11.2f}x {paired:13.2f}x"
        )


def write_bag(path: Path, storage: str, n: int, image: np.ndarray, compressed: bool) -> None:
    from alvimg.logs.bags import BagWriter

    jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    with BagWriter(path, storage) as bag:
        for i in range(n):
            t = 0.1 * i
            if compressed:
                bag.compressed("/camera/image/compressed", t, jpeg, "jpeg")
            else:
                bag.image("/camera/image", t, np.roll(image, i, axis=1))
            bag.odometry("/odom", t, (0.01 * i, 0.0, 0.0), 0.01 * i)


def bare_read(path: Path) -> int:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    count = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            count += 1
    return count


def bench_import(work: Path, n: int) -> None:
    from alvimg.logs import import_source

    paths, _ = render_frames(work, 1024, 1)
    big = cv2.imread(str(paths[0]))
    small = cv2.resize(big, (256, 128), interpolation=cv2.INTER_AREA)
    print(f"\n## Import throughput, {n}-frame bags (+ {n} Odometry messages)")
    print(f"{'bag':40s} {'MB':>6s} {'bare read f/s':>14s} {'import f/s':>11s} {'ratio':>7s}")
    for storage, image, compressed, label in (
        ("sqlite3", big, True, "ROS 2 sqlite3, JPEG 1024x512"),
        ("mcap", big, True, "ROS 2 MCAP, JPEG 1024x512"),
        ("ros1", big, True, "ROS 1, JPEG 1024x512"),
        ("sqlite3", small, False, "ROS 2 sqlite3, raw bgr8 256x128"),
    ):
        bag = work / f"bench_{storage}_{'jpg' if compressed else 'raw'}"
        if storage == "ros1":
            bag = bag.with_suffix(".bag")
        write_bag(bag, storage, n, image, compressed)
        size = sum(p.stat().st_size for p in ([bag] if bag.is_file() else bag.iterdir()))
        t = time.perf_counter()
        bare_read(bag)
        t_bare = time.perf_counter() - t
        out = work / f"out_{bag.name}"
        t = time.perf_counter()
        import_source(bag, out)
        t_import = time.perf_counter() - t
        print(
            f"{label:40s} {size / 1e6:6.0f} {n / t_bare:14.0f} {n / t_import:11.0f} "
            f"{t_import / t_bare:7.2f}x"
        )
        shutil.rmtree(out)
        shutil.rmtree(bag) if bag.is_dir() else bag.unlink()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latency-frames", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads for latency")
    parser.add_argument("--frames", type=int, default=1000, help="frames per bag")
    parser.add_argument("--no-import", action="store_true", help="latency only")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: temp)")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_home_"))
    work.mkdir(parents=True, exist_ok=True)
    cv2.setNumThreads(args.threads)
    try:
        bench_latency(work, args.latency_frames, args.rounds)
        if not args.no_import:
            bench_import(work, args.frames)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
