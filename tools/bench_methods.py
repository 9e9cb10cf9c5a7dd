"""Every homing method on every benchmark grid: one table, written to ``docs/methods.md``.

Usage::

    python tools/bench_methods.py [--work DIR] [--out docs/methods.md] [--skip-hall]
        [--dataset NAME=PATH ...]

For each dataset (``office_grid``; a 9 x 3 hall rendered here on first use, see ``HALL``; the
conditions sets under ``datasets/office_conditions/*`` when they exist) it runs
``alvimg evaluate`` three times: the feature methods with ``--align features``, the default
methods with ``--align compass``, and the holistic methods (their own run: slow). Orientation-invariant methods (``hiss``,
``min_warping``, ``warping_1d``) use no alignment; they are scored in each current view's
true heading (the dataset's ``heading_true``), so their rows are the "true headings" rows.

It prints one table (method x dataset: AAE, median, AAE below 2 m, median below 2 m, CA, RR,
coverage, seconds per pair) and the timing of one 288-column min-warping pair on one core
next to a baseline measured in the same run (one SIFT extraction of a 1024 x 512 panorama,
the cost every feature method pays per image); the machine is shared, so compare ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core for the per-pair timing
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from alvimg.homing import DEFAULT_METHODS, METHOD_INFO  # noqa: E402

# The hall: a long thin furnished office, 9 x 3 captures 0.6 m apart (the layout of the issue's
# "unseen long hall"), rendered like office_grid (1024 wide, supersampled, noise, 2 deg compass).
HALL_RENDER = (
    "office --room 10 5 2.7 --furniture-density 0.85 --nx 9 --ny 3 --spacing 0.6 --width 1024 "
    "--supersample 2 --noise 1.5 --quality 90 --compass-noise 2 --seed 1"
)


def render_hall(path: Path) -> Path:
    """Render the hall with ``alvimg render HALL_RENDER`` into ``path`` (once)."""
    import subprocess

    if not (path / "captures.csv").is_file():
        cmd = [sys.executable, "-m", "alvimg", "render", *HALL_RENDER.split()[:1], str(path)]
        subprocess.run(cmd + HALL_RENDER.split()[1:], check=True, cwd=ROOT)
    return path


def evaluate(ds_path: Path, work: Path, name: str, align: str, methods, tag: str) -> dict:
    """metrics.json of one evaluate run (reused when it is already in ``work``)."""
    from alvimg.evaluate import EvaluateSettings, run_evaluate

    out = work / name / tag
    done = out / "metrics.json"
    settings = EvaluateSettings(
        align=align, method=methods[0], methods=tuple(methods), figures=False
    )
    if done.is_file():
        m = json.loads(done.read_text())
        if list(m["methods"]) == list(settings.methods):
            return m
    t = time.perf_counter()
    result = run_evaluate(ds_path, settings, out_dir=out, cache_dir=work / name / "cache")
    print(f"  {name} align={align}: {time.perf_counter() - t:.0f} s", flush=True)
    return result.metrics


def time_min_warping_pair(ds_path: Path) -> tuple[float, float]:
    """Seconds for one 288-column min-warping pair (strips ready), and for one SIFT image."""
    import cv2

    from alvimg.dataset import load_dataset
    from alvimg.homing.warping import WarpingSettings, min_warp, panorama_strip, warp_view
    from alvimg.loading import read_image

    cv2.setNumThreads(1)
    ds = load_dataset(ds_path)
    s = WarpingSettings()
    imgs = [read_image(ds.image_path(i)) for i in (0, 1)]
    planes = [  # as the method stores them per capture (with the sub-column refinement)
        warp_view(panorama_strip(im, ds.projection, s, oversample=s.oversample), s, s.oversample)
        for im in imgs
    ]
    min_warp(planes[0], planes[1], s)  # warm the model tables
    t_mw = []
    for _ in range(5):
        t = time.perf_counter()
        min_warp(planes[0], planes[1], s)
        t_mw.append(time.perf_counter() - t)
    sift = cv2.SIFT_create()
    t_sift = []
    for _ in range(3):
        t = time.perf_counter()
        sift.detectAndCompute(imgs[0], None)
        t_sift.append(time.perf_counter() - t)
    return float(np.median(t_mw)), float(np.median(t_sift))


def table(rows) -> str:
    head = (
        "| dataset | align | method | AAE (deg) | median (deg) | AAE < 2 m | median < 2 m "
        "| AAE >= 2 m | CA | RR | coverage | s / pair |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['align']} | {r['method']} | {r['aae']:.2f} | {r['median']:.2f} "
            f"| {r['aae_near']:.2f} | {r['median_near']:.2f} | {r['aae_far']:.2f} "
            f"| {r['ca']:.3f} | {r['rr']:.3f} | {r['coverage']:.3f} | {r['s_per_pair']:.4f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/alvimg_bench_methods"))
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "methods.md")
    ap.add_argument("--skip-hall", action="store_true")
    ap.add_argument("--hall", type=Path, default=None, help="hall folder [default: WORK/hall_grid]")
    ap.add_argument("--dataset", action="append", default=[], help="NAME=PATH, repeatable")
    ap.add_argument("--only", default="", help="score only the datasets whose name starts so")
    args = ap.parse_args()

    datasets = {"office_grid": ROOT / "datasets" / "office_grid"}
    if not args.skip_hall:
        datasets["hall_grid"] = render_hall(args.hall or args.work / "hall_grid")
    conditions = ROOT / "datasets" / "office_conditions"
    missing_conditions = not conditions.is_dir()
    if not missing_conditions:
        for sub in sorted(p for p in conditions.iterdir() if (p / "captures.csv").is_file()):
            datasets[f"conditions/{sub.name}"] = sub
    for item in args.dataset:
        name, _, path = item.partition("=")
        datasets[name] = Path(path)

    t_pair, t_sift = time_min_warping_pair(datasets["office_grid"])
    datasets = {k: v for k, v in datasets.items() if k.startswith(args.only)}
    print(
        f"one 288-column min-warping pair, one core: {t_pair:.3f} s; one SIFT extraction of a "
        f"panorama (baseline, same run): {t_sift:.3f} s; ratio {t_pair / t_sift:.2f}"
    )
    rows = []
    for name, path in datasets.items():
        feature_methods = [k for k, v in METHOD_INFO.items() if not v.images]
        holistic = [k for k, v in METHOD_INFO.items() if v.images]
        for align, methods, tag in (
            ("features", feature_methods, "features"),
            ("compass", list(DEFAULT_METHODS), "compass"),
            ("features", holistic, "holistic"),  # slow: its own run, cached on its own
        ):
            m = evaluate(path, args.work, name, align, methods, tag)
            timings = m.get("timings_s", {})
            for method, mm in m["methods"].items():
                needs_alignment = METHOD_INFO[method].alignment
                if align == "compass" and not needs_alignment:
                    continue  # orientation-invariant: the same as the features row
                rows.append(
                    {
                        "dataset": name,
                        "align": align if needs_alignment else "(own)",
                        "method": method,
                        "aae": mm["aae_deg"],
                        "median": mm["median_deg"],
                        "aae_near": mm["aae_below_2m_deg"],
                        "median_near": mm["median_below_2m_deg"],
                        "aae_far": mm["aae_by_distance_deg"].get(">=2", float("nan")),
                        "ca": mm.get("ca", float("nan")),
                        "rr": mm.get("rr", float("nan")),
                        "coverage": mm.get("coverage", 1.0),
                        "s_per_pair": timings.get(f"method_{method}", float("nan"))
                        / max(mm["n_pairs"], 1),
                        "compass": mm.get("compass_error_median_deg"),
                        "compass_2deg": mm.get("compass_frac_within_2deg"),
                    }
                )
    text = table(rows)
    print(text)
    compass = [
        f"- {r['dataset']}: `{r['method']}` own compass, median error {r['compass']:.2f} deg, "
        f"{100 * r['compass_2deg']:.1f}% of pairs within 2 deg"
        for r in rows
        if r["compass"] is not None
    ]
    doc = DOC.format(
        table=text,
        compass="\n".join(compass),
        t_pair=t_pair,
        t_sift=t_sift,
        ratio=t_pair / t_sift,
        conditions=(
            "datasets/office_conditions is not in this tree yet, so no conditions rows."
            if missing_conditions
            else "Each condition under datasets/office_conditions is scored on its own (homes and "
            "current views from the same condition; cross-condition scoring against "
            "office_grid's homes is not part of this benchmark)."
        ),
        hall_head=HALL_RENDER.split()[0],
        hall_tail=" ".join(HALL_RENDER.split()[1:]),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(doc)
    print(f"wrote {args.out}")


DOC = """# Homing methods compared

Written by `python tools/bench_methods.py` (every number below comes from that run).

Methods (`alvimg evaluate --methods all`; the default scores `{default}`):

- `alv`, `alv_matched`: the Average Landmark Vector over every keypoint / over the landmarks
  matched between the views (needs the alignment).
- `hiss`: Homing in Scale Space in Churchill and Vardy's reference form (azimuths, counts times
  unit group means, current frame; needs no alignment). `hiss_3d`: alvimg's earlier form.
- `epipolar`: the translation direction from the verified matches given the rotation
  (RANSAC over pairs of matches and a least-squares refit of `t . (h x c) = 0`; the essential
  model's rotation and translation with `--align features`); abstains on weak evidence.
- `min_warping`: min-warping (Moeller, Krzykawski and Gerstmayr 2010) on 288 x 48 strips,
  scale-plane stack of NSAD column distances, coarse-to-fine (alpha, psi) search, own compass.
- `warping_1d`: Franz et al.'s (1998) 1-D warping of the horizon, own compass.

Rows with align `(own)` are orientation-invariant methods, scored in each current view's true
heading (they use no alignment). AAE: mean angular error per home, then over homes, over the
pairs a method answered; coverage: the fraction answered. "< 2 m": the answered pairs less
than 2 m apart. CA: catchment area, RR: return ratio (agents that
get no direction stop). s / pair: the method's own time in evaluate (features and matching,
shared by the feature methods, excluded), on a shared two-core machine.

{table}

Own compasses against the true headings:

{compass}

One 288-column min-warping pair on one core: {t_pair:.3f} s (one SIFT extraction of a 1024 x 512
panorama in the same run: {t_sift:.3f} s, ratio {ratio:.2f}).

The hall (a long thin office, 9 x 3 captures 0.6 m apart), rendered by the script on first
use: `alvimg render {hall_head} DIR {hall_tail}`.

{conditions}
""".replace("{default}", ", ".join(DEFAULT_METHODS))


if __name__ == "__main__":
    main()
